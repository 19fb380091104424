"""The public on-disk layouts, read unchanged and written the same way (docs/data.md).

SP-RT-1: <root>/info.json + <root>/{train,valid,test}/episode<N>/ with exactly two images
(sorted names: before, after). SP-HSR: <root>/hsr_info.json + <root>/hsr_data/hsr_episode<N>/.
An episode folder may also hold a frames/ subfolder (evenly spaced video frames).
"""

from __future__ import annotations

import hashlib
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from spom.atomic import atomic_write_bytes, atomic_write_json, replace_dir, writing
from spom.data.episode import Episode
from spom.data.images import check_image_file, image_error, is_image_file, save_jpeg
from spom.data.io import read_json
from spom.errors import SpomError

SPLITS = ("train", "valid", "test")
# Out-of-distribution test splits a builder may add (docs/data.md): episodes seen from
# cameras training never used, of tasks it never saw, or from another robot and simulator.
OOD_SPLITS = ("test-camera", "test-task", "test-paraphrase", "test-platform")


def _episode_sort_key(name: str):
    m = re.search(r"(\d+)$", name)
    return (int(m.group(1)) if m else -1, name)


@dataclass
class Dataset:
    root: Path
    layout: str  # "sp-rt-1" or "sp-hsr"
    splits: dict[str, list[Episode]]
    problems: list[str] = field(default_factory=list)  # "episode12: not exactly two images (3)"

    def split(self, name: str) -> list[Episode]:
        if name not in self.splits:
            have = ", ".join(self.splits) or "none"
            raise SpomError(f"{self.root}: dataset has no '{name}' split (found: {have})")
        return self.splits[name]

    def all_episodes(self) -> list[Episode]:
        return [e for eps in self.splits.values() for e in eps]

    @property
    def info_path(self) -> Path:
        return self.root / ("info.json" if self.layout == "sp-rt-1" else "hsr_info.json")


def _read_info(path: Path) -> dict:
    info = read_json(path)
    if not isinstance(info, dict):
        raise SpomError(f"{path}: expected an object mapping episode names to entries")
    return info


def _load_episode(name: str, folder: Path, entry, split: str) -> tuple[Episode | None, str | None]:
    if not isinstance(entry, dict):
        return None, "info entry is not an object"
    text = entry.get("description")
    if not isinstance(text, str) or not text.strip():
        return None, "missing or empty 'description'"
    label = entry.get("succeeded")
    if label is not None and not isinstance(label, bool):
        return None, f"'succeeded' is not a boolean ({label!r})"
    images = sorted(p for p in folder.iterdir() if is_image_file(p))
    if len(images) != 2:
        return None, f"not exactly two images ({len(images)})"
    for p in images:
        why = image_error(p)
        if why:
            return None, f"unreadable image {p.name} ({why})"
    frames_dir = folder / "frames"
    frames = sorted(p for p in frames_dir.iterdir() if is_image_file(p)) if frames_dir.is_dir() else []
    extra = {k: v for k, v in entry.items() if k not in ("description", "succeeded")}
    return Episode(name, text, images[0], images[1], label, split, extra, frames), None


def read_dataset(root, strict: bool = False) -> Dataset:
    """Read an SP-RT-1 or SP-HSR folder. Malformed episodes are skipped and listed in
    `problems` (by episode name); with strict=True the first one is an error."""
    root = Path(root)
    if not root.is_dir():
        raise SpomError(f"{root}: dataset folder not found")
    if (root / "info.json").is_file():
        layout, info_path, folders = "sp-rt-1", root / "info.json", {s: root / s for s in SPLITS + OOD_SPLITS}
    elif (root / "hsr_info.json").is_file():
        layout, info_path, folders = "sp-hsr", root / "hsr_info.json", {"test": root / "hsr_data"}
    else:
        raise SpomError(f"{root}: no info.json (SP-RT-1 layout) or hsr_info.json (SP-HSR layout)")
    info = _read_info(info_path)
    problems: list[str] = []
    splits: dict[str, list[Episode]] = {}
    seen: set[str] = set()
    for split, folder in folders.items():
        if not folder.is_dir():
            continue
        eps = []
        for d in sorted((p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")),
                        key=lambda p: _episode_sort_key(p.name)):
            seen.add(d.name)
            if d.name not in info:
                if any(d.iterdir()):  # an empty folder without an entry holds no episode at all
                    problems.append(f"{d.name}: folder has no entry in {info_path.name}")
                continue
            ep, why = _load_episode(d.name, d, info[d.name], split)
            if why:
                problems.append(f"{d.name}: {why}")
            else:
                eps.append(ep)
        splits[split] = eps
    # info.json lists every split's episodes; when a split folder is absent (a dataset holding
    # only test/, say) an entry without a folder may belong to it, so it is not a problem.
    if all(folders[s].is_dir() for s in (SPLITS if layout == "sp-rt-1" else ("test",))):
        for name in sorted(set(info) - seen, key=_episode_sort_key):
            problems.append(f"{name}: entry in {info_path.name} has no episode folder")
    if strict and problems:
        raise SpomError(f"{root}: malformed dataset: {problems[0]}" +
                        (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
    return Dataset(root, layout, splits, problems)


DROP = object()  # an update_info value that removes the field


def update_info(ds: Dataset, fields: dict[str, dict]) -> Path:
    """Merge fields into episodes' info entries ({episode name: {field: value}}; the value DROP
    removes a field) and rewrite the info file atomically; every other entry and field is kept."""
    path = ds.info_path
    info = _read_info(path)
    for name, updates in fields.items():
        entry = info[name]
        for k, v in updates.items():
            if v is DROP:
                entry.pop(k, None)
            else:
                entry[k] = v
    atomic_write_json(path, info)
    return path


def problems_summary(ds: Dataset) -> str:
    """'skipped 3 malformed episodes: 2 not exactly two images, 1 ...' or ''."""
    if not ds.problems:
        return ""
    kinds: dict[str, int] = {}
    for p in ds.problems:
        why = p.split(": ", 1)[1]
        why = re.sub(r"\s*\(.*\)$", "", why)
        why = re.sub(r"^unreadable image .*", "unreadable image", why)
        kinds[why] = kinds.get(why, 0) + 1
    parts = ", ".join(f"{n} {k}" for k, n in sorted(kinds.items(), key=lambda kv: -kv[1]))
    return f"skipped {len(ds.problems)} malformed episode(s): {parts}"


def existing_info(root: Path) -> dict:
    """The info entries of the dataset a writer would continue at `root` ({} for a new or empty
    folder). SpomError for a file, or for a folder holding anything but a dataset: spom writes
    only into folders that are empty or hold its own layout."""
    if root.exists() and not root.is_dir():
        raise SpomError(f"{root}: is a file, not a dataset folder")
    info_path = root / "info.json"
    if info_path.is_file():
        return _read_info(info_path)
    if root.is_dir() and any(root.iterdir()):
        raise SpomError(f"{root}: folder is not empty and holds no dataset (no info.json); "
                        "use a new or empty folder")
    return {}


class DatasetWriter:
    """Writes the SP-RT-1 layout one episode at a time, resumably.

    An episode's folder is written under a temp name and renamed into place, then info.json is
    rewritten atomically (at most once a second, and on flush()); an interrupted build therefore
    leaves only whole episodes. Each episode is noted in PENDING before its folder is made, and
    the note is dropped once info.json lists it: on the next open, the folders of noted episodes
    without an entry (killed before it was flushed) are removed and rebuilt. Nothing else is
    ever removed: folders spom did not write stay as they are.
    """

    FLUSH_EVERY_S = 1.0  # rewriting info.json per episode would cost O(n²) over a large build
    PENDING = ".spom-pending"  # "<split>/<name>" per line

    def __init__(self, root, link: bool = False):
        self.root = Path(root)
        self.link = link  # image files are symlinked instead of copied
        self.info: dict = existing_info(self.root)
        with writing(self.root):
            self.root.mkdir(parents=True, exist_ok=True)
        self.info_path = self.root / "info.json"
        self._pending = self.root / self.PENDING
        self._flushed_at = 0.0
        self._remove_unfinished()
        if not self.info_path.exists():
            self.flush()  # the folder is a dataset from the start: a rerun after a kill may continue it

    def _remove_unfinished(self) -> None:
        if not self._pending.is_file():
            return
        for line in self._pending.read_text().splitlines():
            split, _, name = line.partition("/")
            if split not in SPLITS + OOD_SPLITS or not _plain_name(name):
                continue
            unfinished = [f".tmp-{name}"] + ([] if name in self.info else [name])
            for d in (self.root / split / n for n in unfinished):
                if d.is_dir() and not d.is_symlink():
                    shutil.rmtree(d)
        self._pending.unlink()

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.flush()

    def has(self, name: str) -> bool:
        return name in self.info

    def write(self, name: str, split: str, instruction: str, before, after, label: bool | None,
              extra: dict | None = None, frames=()) -> None:
        """before/after/frames: RGB uint8 arrays (written as JPEG), image files (copied as is) or
        encoded JPEG/PNG bytes (written as is)."""
        if split not in SPLITS + OOD_SPLITS:
            raise SpomError(f"unknown split {split!r} (expected one of {', '.join(SPLITS + OOD_SPLITS)})")
        if not _plain_name(name):
            raise SpomError(f"episode name {name!r}: must be a plain folder name")
        clash = sorted({"description", "succeeded"} & set(extra or {}))
        if clash:
            raise SpomError(f"{name}: extra field {clash[0]!r} would replace the episode's "
                            "instruction or label")
        final = self.root / split / name
        if (final.exists() or final.is_symlink()) and name not in self.info:
            raise SpomError(f"{final}: already exists and is not an episode of this dataset; "
                            "move it elsewhere")
        with open(self._pending, "a") as f:  # before anything is made: a kill leaves it noted
            f.write(f"{split}/{name}\n")
        tmp = self.root / split / f".tmp-{name}"
        try:
            with writing(final):  # a full disk: one line naming the episode, no temp folder left
                if tmp.exists():  # spom's own temp name: what an interrupted write of `name` left
                    shutil.rmtree(tmp)
                tmp.mkdir(parents=True)
                _put_image(before, tmp / "0", self.link)
                _put_image(after, tmp / "1", self.link)
                if len(frames):
                    (tmp / "frames").mkdir()
                    for i, f in enumerate(frames):
                        _put_image(f, tmp / "frames" / f"{i:03d}", self.link)
                replace_dir(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.info[name] = {"description": instruction, "succeeded": label, **(extra or {})}
        if time.monotonic() - self._flushed_at > self.FLUSH_EVERY_S:
            self.flush()

    def flush(self) -> None:
        ordered = dict(sorted(self.info.items(), key=lambda kv: _episode_sort_key(kv[0])))
        atomic_write_json(self.info_path, ordered)
        # Notes of episodes now listed are dropped; one whose entry is missing (an interrupt
        # between its folder's rename and its entry, then this flush on the way out) is kept,
        # so the next open removes its folder and the build makes it again.
        notes = self._pending.read_text().splitlines() if self._pending.is_file() else []
        left = [n for n in notes if n.partition("/")[2] not in self.info]
        if left:
            atomic_write_bytes(self._pending, "".join(f"{n}\n" for n in left).encode(), durable=False)
        else:
            self._pending.unlink(missing_ok=True)
        self._flushed_at = time.monotonic()


def _plain_name(name: str) -> bool:
    return bool(name) and name == Path(name).name and not name.startswith(".") and "\n" not in name


def _put_image(img, stem: Path, link: bool = False) -> None:
    if isinstance(img, (str, Path)):
        check_image_file(img)  # copying a FIFO or /dev/zero would never end
        target = stem.with_suffix(Path(img).suffix.lower())
        if link:
            target.symlink_to(Path(img).resolve())
        else:
            shutil.copyfile(img, target)
    elif isinstance(img, bytes):  # an encoded image (e.g. an RLDS frame), kept byte for byte
        suffix = ".png" if img.startswith(b"\x89PNG") else ".jpg"
        stem.with_suffix(suffix).write_bytes(img)
    else:
        save_jpeg(img, stem.with_suffix(".jpg"))


def fingerprint(ds: Dataset) -> str:
    """Identifies a dataset's contents cheaply: the info file and every image's path and size."""
    h = hashlib.sha256()
    h.update(ds.info_path.read_bytes())
    for ep in ds.all_episodes():
        for p in (ep.before, ep.after):
            h.update(f"{p.relative_to(ds.root)}:{p.stat().st_size};".encode())
    return h.hexdigest()[:16]
