"""RLDS episodes as TFDS prepares them (Open X-Embodiment's RT-1: `fractal20220817_data`).

A prepared TFDS folder holds `dataset_info.json` (name, version, splits with their shard lengths),
`features.json` (the feature schema) and shards `<name>-<split>.tfrecord-00000-of-01024`. Each
record is one episode as a tf.train.Example whose `steps` features are flattened into
`steps/<path>` keys holding every step's values one after another: for RT-1,
`steps/observation/image` (one JPEG per step, 256x320x3), `steps/observation/
natural_language_instruction` (one UTF-8 string per step), `steps/reward` (float32 per step, 1 at
the end of a successful episode), and `steps/is_first` / `is_last` / `is_terminal` (bools, stored
as int64).
"""

from __future__ import annotations

import re
from pathlib import Path

from spom.data.images import check_encoded
from spom.data.io import read_json
from spom.data.recipe import SourceEpisode
from spom.data.tfrecord import Example, read_record_at
from spom.errors import SpomError

IMAGE = "steps/observation/image"
INSTRUCTION = "steps/observation/natural_language_instruction"
# Other Open X-Embodiment datasets put the instruction at the step level.
INSTRUCTION_FALLBACKS = (INSTRUCTION, "steps/language_instruction")
REWARD = "steps/reward"
IS_FIRST, IS_LAST, IS_TERMINAL = "steps/is_first", "steps/is_last", "steps/is_terminal"
_SHARD = re.compile(r"^(?P<name>.+)-(?P<split>[^-.]+)\.tfrecord-(?P<i>\d{5})-of-(?P<n>\d{5})$")


def declared_features(schema: dict, prefix: str = "") -> dict[str, dict]:
    """features.json → {"steps/observation/image": {"pythonClassName": ..., "image": ...}, ...};
    ValueError naming the feature where the schema is not TFDS's."""
    where = prefix.rstrip("/") or "the top level"
    if not isinstance(schema, dict):
        raise ValueError(f"feature {where} is not an object")
    out = {}
    features_dict = schema.get("featuresDict", {})
    inner = features_dict.get("features") if isinstance(features_dict, dict) else None
    if inner is None and "sequence" in schema:
        sequence = schema["sequence"]
        if not isinstance(sequence, dict) or "feature" not in sequence:
            raise ValueError(f"the sequence at {where} has no 'feature'")
        return declared_features(sequence["feature"], prefix)
    if inner is None:
        return {prefix.rstrip("/"): schema}
    if not isinstance(inner, dict):
        raise ValueError(f"the features of {where} are not an object")
    for name, sub in inner.items():
        out.update(declared_features(sub, f"{prefix}{name}/"))
    return out


def _count(x) -> int | None:
    """An episode count as dataset_info.json writes it ("12", or 12); None for anything else."""
    if isinstance(x, int) and not isinstance(x, bool):
        return x if x >= 0 else None
    if isinstance(x, str) and x.isascii() and x.isdigit() and len(x) < 20:
        return int(x)
    return None


class RLDSSource:
    """Streams the episodes of one split of a prepared TFDS/RLDS folder."""

    kind = "rt1-rlds"

    def __init__(self, root, split: str = "train", image_key: str = IMAGE):
        root = Path(root)
        if not root.is_dir():
            raise SpomError(f"{root}: RLDS folder not found")
        shards = sorted(p for p in root.rglob(f"*-{split}.tfrecord-*") if _SHARD.match(p.name))
        if not shards:
            raise SpomError(f"{root}: no TFRecord shards of split '{split}' "
                            f"(expected names like <dataset>-{split}.tfrecord-00000-of-01024)")
        folders = {p.parent for p in shards}
        if len(folders) > 1:
            raise SpomError(f"{root}: shards of split '{split}' in several folders "
                            f"({', '.join(sorted(str(f) for f in folders))}); point --source at one")
        self.root, self.split, self.image_key = folders.pop(), split, image_key
        self.shards = shards
        n = {int(_SHARD.match(p.name)["n"]) for p in shards}
        if len(n) != 1 or len(shards) != n.pop():
            raise SpomError(f"{self.root}: incomplete shard set for split '{split}' "
                            f"({len(shards)} files; their names say otherwise)")
        self.info = self._dataset_info()
        self._check_features()

    def _dataset_info(self) -> dict:
        path = self.root / "dataset_info.json"
        info = read_json(path) if path.is_file() else {}
        if not isinstance(info, dict) or not isinstance(info.get("splits", []), list):
            raise SpomError(f"{path}: not a TFDS dataset info (expected an object with a list of 'splits')")
        lengths = None
        for s in info.get("splits", []):
            if isinstance(s, dict) and s.get("name") == self.split and "shardLengths" in s:
                lengths = s["shardLengths"]
                if not isinstance(lengths, list) or not all(_count(x) is not None for x in lengths):
                    raise SpomError(f"{path}: 'shardLengths' of split '{self.split}' is not a list of "
                                    f"episode counts (got {lengths!r})")
                lengths = [_count(x) for x in lengths]
        if lengths is not None and len(lengths) != len(self.shards):
            raise SpomError(f"{path}: lists {len(lengths)} shards for split '{self.split}', "
                            f"the folder has {len(self.shards)}")
        return {"name": info.get("name"), "version": info.get("version"), "shard_lengths": lengths}

    def _check_features(self) -> None:
        path = self.root / "features.json"
        if not path.is_file():
            return  # the records themselves are checked as they are read
        try:
            declared = declared_features(read_json(path))
        except ValueError as e:
            raise SpomError(f"{path}: not a TFDS feature schema ({e})") from None
        for key in (self.image_key, REWARD, IS_FIRST, IS_LAST):
            if key not in declared:
                raise SpomError(f"{path}: no feature '{key}' (declared: "
                                f"{', '.join(sorted(declared)[:12])}...)")
        image = declared[self.image_key].get("image", {})
        fmt = image.get("encodingFormat", "png") if isinstance(image, dict) else None
        if fmt not in ("jpeg", "png"):
            raise SpomError(f"{path}: '{self.image_key}' is encoded as {fmt!r}, not jpeg or png")
        if not any(k in declared for k in INSTRUCTION_FALLBACKS):
            raise SpomError(f"{path}: no instruction feature (looked for "
                            f"{', '.join(INSTRUCTION_FALLBACKS)})")

    def describe(self) -> dict:
        return {"format": "rlds", "path": str(self.root.resolve()), "split": self.split,
                "image": self.image_key, "dataset": self.info["name"],
                "version": self.info["version"],
                "shards": [[p.name, p.stat().st_size] for p in self.shards]}

    def total(self) -> int | None:
        lengths = self.info["shard_lengths"]
        return sum(lengths) if lengths is not None else None

    def _episode(self, data: bytes, where: str) -> Example:
        try:
            return Example(data)
        except ValueError as e:
            raise SpomError(f"{where}: {e}") from None

    def scan(self):
        index = 0
        for shard in self.shards:
            try:
                f = open(shard, "rb")
            except OSError as e:
                raise SpomError(f"{shard}: cannot open ({e.strerror})") from None
            with f:  # one record in memory at a time
                record = 0
                while True:
                    offset = f.tell()
                    where = f"{shard}: episode {index} (record {record})"
                    data = read_record_at(f, where)
                    if data is None:
                        break
                    ep = self._describe_episode(self._episode(data, where), where, index, {
                        "source_shard": shard.name, "source_record": record,
                        "source_offset": offset})
                    del data  # before the next read: one episode in memory, not two
                    yield ep
                    index += 1
                    record += 1

    def _describe_episode(self, ex: Example, where: str, index: int, loc: dict) -> SourceEpisode:
        missing = [k for k in (self.image_key, REWARD, IS_FIRST, IS_LAST) if k not in ex]
        key = next((k for k in INSTRUCTION_FALLBACKS if k in ex), None)
        if key is None:
            missing.append(INSTRUCTION)
        if missing:
            raise SpomError(f"{where}: missing feature {', '.join(missing)}")
        try:
            rewards = ex.float_list(REWARD)
            first, last = ex.int64_list(IS_FIRST), ex.int64_list(IS_LAST)
            texts = ex.bytes_list(key)
            frames = ex.count(self.image_key)
        except ValueError as e:
            raise SpomError(f"{where}: {e}") from None
        steps = len(rewards)
        if steps == 0:
            raise SpomError(f"{where}: episode has no steps")
        if not (len(first) == len(last) == len(texts) == frames == steps):
            raise SpomError(f"{where}: step features disagree on the number of steps (reward "
                            f"{steps}, image {frames}, instruction {len(texts)}, is_first "
                            f"{len(first)}, is_last {len(last)})")
        if first[0] != 1 or last[-1] != 1:
            raise SpomError(f"{where}: is_first/is_last do not mark the first and last step")
        bad = sorted({float(r) for r in rewards} - {0.0, 1.0})
        if bad:
            raise SpomError(f"{where}: '{REWARD}' is not binary (values {bad[:3]})")
        try:
            text = texts[0].decode("utf-8")
        except UnicodeDecodeError:
            raise SpomError(f"{where}: '{key}' is not UTF-8 text") from None
        if not text.strip():
            raise SpomError(f"{where}: empty instruction in '{key}'")
        reward = float(rewards.max())
        return SourceEpisode(index, text, reward == 1.0, reward, steps, loc)

    def frames(self, ep: SourceEpisode, picks: list[int]) -> list[bytes]:
        shard = self.root / ep.where["source_shard"]
        record = ep.where["source_record"]
        where = f"{shard}: episode {ep.index} (record {record})"
        try:
            with open(shard, "rb") as f:
                f.seek(ep.where["source_offset"])
                data = read_record_at(f, where)
        except OSError as e:
            raise SpomError(f"{where}: cannot read ({e.strerror})") from None
        if data is None:
            raise SpomError(f"{where}: record missing (the shard changed since it was scanned)")
        ex = self._episode(data, where)
        try:
            steps = ex.count(self.image_key) if self.image_key in ex else 0
            if any(not 0 <= i < steps for i in picks):
                raise SpomError(f"{where}: no step {max(picks)} image (the record holds {steps}; the shard "
                                "changed since it was scanned)")
            images = ex.bytes_list(self.image_key, picks)
        except ValueError as e:
            raise SpomError(f"{where}: {e}") from None
        return [check_encoded(img, f"{where}: step {i} image") for i, img in zip(picks, images)]
