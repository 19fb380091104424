"""The SP-RT-1 recipe (docs/data.md), for any source of robot episodes with a binary outcome.

From each episode: the first and last image, the label from its binary reward or success flag,
the instruction normalised (lower case, single spaces, no trailing period). Cleansing: listed
episodes are negatives whose label is wrong (the robot did succeed); each gets another
instruction drawn from the dataset's own instructions, so the episode stays a true negative.
Optional caps on the total and on positives; splits by episode, 11,915 / 1,000 / 1,000 for
SP-RT-1's 13,915 and proportionally for other totals.

A build is a pure function of (source, options): the source is scanned once (metadata only,
streamed) into an index kept beside the output, every choice is drawn from seeded generators,
and the output is written episode by episode (spom.data.build), so an interrupted build continues
where it stopped and ends with the same files.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator, Protocol

import numpy as np
from tqdm import tqdm

from spom.atomic import atomic_write_bytes
from spom.data.build import resumable_build, rng
from spom.errors import SpomError

SP_RT1_SPLITS = (11_915, 1_000, 1_000)
INDEX_NAME = ".source-index.jsonl"  # the scanned source, so a resumed build need not rescan


@dataclass
class SourceEpisode:
    index: int  # the source's own episode number (RLDS: position in the split; LeRobot: episode_index)
    instruction: str  # as the source has it
    label: bool
    reward: float | None  # the value the label was read from
    steps: int
    where: dict = field(default_factory=dict)  # how the reader finds it again; kept in the info entry


class Source(Protocol):
    kind: str  # "rt1-rlds", "lerobot", ...

    def describe(self) -> dict: ...  # identifies the source: a resumed build must match it

    def total(self) -> int | None: ...  # episodes, when known up front (progress bar)

    def scan(self) -> Iterator[SourceEpisode]: ...  # metadata only, streamed

    def frames(self, ep: SourceEpisode, picks: list[int]) -> list: ...  # arrays or encoded bytes


@dataclass(frozen=True)
class RecipeConfig:
    seed: int = 0
    max_episodes: int | None = None
    max_positives: int | None = None
    split_sizes: tuple[int, int, int] = SP_RT1_SPLITS  # proportions of train / valid / test
    frames: int = 0  # evenly spaced video frames per episode (0: none)
    cleansing: str | None = None  # file listing source episodes whose negative label is wrong


def normalise_instruction(text: str) -> str:
    return re.sub(r"\s+", " ", text).strip().rstrip(".").strip().lower()


def split_counts(total: int, sizes=SP_RT1_SPLITS) -> tuple[int, int, int]:
    """(train, valid, test) for `total` episodes in the proportions `sizes`; train takes the rest."""
    whole = sum(sizes)
    valid = round(total * sizes[1] / whole)
    test = round(total * sizes[2] / whole)
    return total - valid - test, valid, test


def read_cleansing(path, episodes: dict[int, SourceEpisode]) -> set[int]:
    """Episode numbers from a cleansing file: one per line ("17" or "episode17"), '#' comments."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise SpomError(f"{path}: cannot read cleansing file ({e})") from None
    listed = set()
    for n, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        m = re.fullmatch(r"(?:episode)?(\d+)", text)
        if not m:
            raise SpomError(f"{path} line {n}: expected a source episode number, got {text!r}")
        i = int(m.group(1))
        if i not in episodes:
            raise SpomError(f"{path} line {n}: episode {i} is not in the source")
        if episodes[i].label:
            raise SpomError(f"{path} line {n}: episode {i} is labelled successful; only negatives "
                            "can be cleansed")
        listed.add(i)
    return listed


@dataclass(frozen=True)
class Planned:
    name: str
    split: str
    instruction: str
    ep: SourceEpisode
    cleansed: bool


def plan(episodes: list[SourceEpisode], config: RecipeConfig, cleansed: set[int]) -> list[Planned]:
    """Which episodes, in which split, with which instruction. Depends only on the source's
    episodes and the config."""
    if not episodes:
        return []
    order = [episodes[i] for i in rng(config.seed, 1).permutation(len(episodes))]
    pos = [e for e in order if e.label]
    neg = [e for e in order if not e.label]
    if config.max_positives is not None:
        pos = pos[:config.max_positives]
    if config.max_episodes is not None and config.max_positives is not None:
        pos = pos[:config.max_episodes]  # positives as asked, negatives fill the rest
        neg = neg[:config.max_episodes - len(pos)]
    chosen = {e.index for e in pos + neg}
    picked = [e for e in order if e.index in chosen]
    if config.max_episodes is not None:
        picked = picked[:config.max_episodes]
    n_train, n_valid, _ = split_counts(len(picked), config.split_sizes)
    pool = sorted({normalise_instruction(e.instruction) for e in episodes})
    out = []
    for k, e in enumerate(picked):
        split = "train" if k < n_train else "valid" if k < n_train + n_valid else "test"
        said = normalise_instruction(e.instruction)
        swapped = e.index in cleansed
        if swapped:
            others = [s for s in pool if s != said]
            if not others:
                raise SpomError("cleansing needs at least two distinct instructions in the source")
            said = others[int(rng(config.seed, 2, e.index).integers(len(others)))]
        out.append(Planned(f"episode{e.index}", split, said, e, swapped))
    return sorted(out, key=lambda p: p.ep.index)  # source order: sequential reads


def picks_for(steps: int, frames: int) -> list[int]:
    """Step numbers to read: first, last, then `frames` evenly spaced ones."""
    ends = [0, steps - 1]
    if frames:
        ends += np.linspace(0, steps - 1, frames).round().astype(int).tolist()
    return ends


def _load_index(out: Path, describe: dict) -> list[SourceEpisode] | None:
    path = out / INDEX_NAME
    try:
        with open(path) as f:
            head = json.loads(f.readline())
            if head != {"source": describe}:
                return None
            return [SourceEpisode(**json.loads(line)) for line in f]
    except (OSError, ValueError, TypeError):
        return None


def _scan(source: Source, out: Path, progress: bool) -> list[SourceEpisode]:
    describe = source.describe()
    episodes = _load_index(out, describe)
    if episodes is not None:
        return episodes
    episodes = []
    with tqdm(total=source.total(), desc="scan", unit="episode", disable=None if progress else True) as bar:
        for ep in source.scan():
            episodes.append(ep)
            bar.update()
    lines = [json.dumps({"source": describe})] + [json.dumps(asdict(e)) for e in episodes]
    atomic_write_bytes(out / INDEX_NAME, ("\n".join(lines) + "\n").encode())
    return episodes


def build(source: Source, out, config: RecipeConfig, name: str, progress: bool = True) -> Path:
    """Build a success-prediction dataset at `out` (SP-RT-1 layout + card.json) from `source`."""
    for key in ("max_episodes", "max_positives"):
        v = getattr(config, key)
        if v is not None and v < 1:
            raise SpomError(f"--{key.replace('_', '-')} must be at least 1 (got {v})")
    if len(config.split_sizes) != 3 or min(config.split_sizes) < 0 or sum(config.split_sizes) <= 0:
        raise SpomError(f"--split-sizes: three non-negative numbers, not all zero "
                        f"(got {list(config.split_sizes)})")
    if config.frames < 0 or config.frames == 1:
        raise SpomError(f"--frames must be 0 (none) or at least 2 (got {config.frames})")
    out = Path(out)
    build_opts = {**asdict(config), "split_sizes": list(config.split_sizes),
                  "source": source.describe()}
    if config.cleansing:  # its contents, not only its name, decide the build
        try:
            digest = hashlib.sha256(Path(config.cleansing).read_bytes()).hexdigest()
        except OSError as e:
            raise SpomError(f"{config.cleansing}: cannot read cleansing file ({e.strerror})") from None
        build_opts["cleansing_sha256"] = digest
    card = {"name": name, "source": source.kind, "build": build_opts}
    with resumable_build(out, card, "holds episodes of another build (other source or options); "
                         "use another --out folder or the original options") as writer:
        episodes = _scan(source, out, progress)
        by_index = {e.index: e for e in episodes}
        if len(by_index) != len(episodes):
            raise SpomError(f"{source.describe().get('path')}: source episode numbers are not unique")
        cleansed = read_cleansing(config.cleansing, by_index) if config.cleansing else set()
        planned = plan(episodes, config, cleansed)
        todo = [p for p in planned if not writer.has(p.name)]
        bar = tqdm(total=len(planned), initial=len(planned) - len(todo), desc=name,
                   unit="episode", disable=None if progress else True)
        with bar:
            for p in todo:
                images = source.frames(p.ep, picks_for(p.ep.steps, config.frames))
                extra = {"source": source.kind, "source_episode": p.ep.index, "steps": p.ep.steps,
                         "reward": p.ep.reward, "source_instruction": p.ep.instruction,
                         **p.ep.where}
                if p.cleansed:
                    extra["failure_mode"] = "instruction_swap"  # as SP-MW names a wrong instruction
                writer.write(p.name, p.split, p.instruction, images[0], images[1], p.ep.label,
                             extra, images[2:])
                bar.update()
        card["cleansed_episodes"] = sum(p.cleansed for p in planned)
        card["source_episodes"] = len(episodes)
    return out
