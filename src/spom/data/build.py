"""What every dataset builder shares: seeded generators, and the resumable build.

A build is a pure function of its options: every choice is drawn from generators keyed by the
seed and what is being chosen, and the output is written episode by episode through
DatasetWriter, which keeps whole episodes only. card.json records the options before the first
episode, so a rerun on the same folder continues the same build and one with other options is
refused instead of mixing two builds. Every refusal comes before anything in the folder is
touched.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from spom.data.card import CARD_NAME, write_card
from spom.data.io import read_json
from spom.data.layout import DatasetWriter, existing_info
from spom.errors import SpomError


def rng(*key: int) -> np.random.Generator:
    """The generator of one choice, e.g. rng(seed, 2, episode): independent of every other."""
    return np.random.default_rng(list(key))


# The mix every simulator builder plans, as a block of 30 episodes shuffled per block: 1/3
# negatives, 40% of them instruction swaps; the policy failures are each builder's own.
FAILURE_MODES = ("instruction_swap", "early_stop", "noisy_policy", "wrong_target")
KIND_BLOCK = (["success"] * 20 + ["instruction_swap"] * 4
              + ["early_stop"] * 2 + ["noisy_policy"] * 2 + ["wrong_target"] * 2)
SPLIT_BLOCK = ["train"] * 14 + ["valid"] * 3 + ["test"] * 3  # 70/15/15 per 20 episodes
MAX_EPISODES = 1_000_000
_MAX_ATTEMPTS = 100


def rollout_seed(seed: int, index: int, attempt: int) -> int:
    """The simulator seed of an episode's attempt: distinct for every (index, attempt) of a
    build, so no two episodes (in any splits) share a scene."""
    return (seed * MAX_EPISODES + index) * _MAX_ATTEMPTS + attempt


@dataclass(frozen=True)
class Plan:
    index: int
    task: str
    kind: str  # "success" or a failure mode
    split: str
    camera: str
    series: int = 0  # 0: the build's episodes; 1: those of its held-out tasks (split test-task)

    @property
    def name(self) -> str:
        return f"{'task-' if self.series else ''}episode{self.index}"

    @property
    def key(self) -> int:
        """The plan's part of every draw's key (its rollout seeds, scene and words): the index,
        or past every index of the build for a held-out task's episode."""
        return self.series * MAX_EPISODES + self.index


TASK_SPLIT = "test-task"
HELDOUT_TASK_SHARE = (3, 20)  # held-out-task episodes per build episode: as many as test has


def plan_episodes(seed: int, episodes: int, tasks, cameras, series: int = 0) -> list[Plan]:
    """Task, kind, split and camera of every episode. Each depends only on the seed and the
    episodes before it, so a longer build extends a shorter one; tasks, the mix and the cameras
    are balanced within every block, and splits within every kind (each split gets its share of
    every failure mode, so test accuracy per mode is not left to chance). Series 1 plans the
    episodes of held-out tasks, all in split test-task, from draws of their own."""
    plans, seen = [], {}
    salt = 100 * series
    for i in range(episodes):
        kind = shuffled(KIND_BLOCK, seed, salt + 2, i)
        j = seen[kind] = seen.get(kind, -1) + 1  # how many of this kind came before
        split = shuffled(SPLIT_BLOCK, seed, salt + 3 + 10 * (["success", *FAILURE_MODES].index(kind)), j) \
            if series == 0 else TASK_SPLIT
        plans.append(Plan(i, shuffled(tasks, seed, salt + 1, i), kind, split, shuffled(cameras, seed, salt + 4, i),
                          series))
    return plans


def heldout_task_episodes(episodes: int) -> int:
    """How many episodes of held-out tasks a build of `episodes` adds."""
    num, den = HELDOUT_TASK_SHARE
    return episodes * num // den


def shuffled(block, seed: int, salt: int, i: int):
    """Item i of `block` repeated, each repetition in its own seeded order: a plan balanced
    within every block that a longer build extends."""
    order = rng(seed, salt, i // len(block)).permutation(len(block))
    return block[order[i % len(block)]]


def check_int(name: str, value, low: int, high: int | None = None) -> int:
    """`value` if an integer in [low, high], else SpomError naming the option --name."""
    if isinstance(value, bool) or not isinstance(value, int) or value < low or \
            (high is not None and value > high):
        bound = f"between {low} and {high}" if high is not None else f"at least {low}"
        raise SpomError(f"--{name} must be an integer {bound} (got {value!r})")
    return value


def check_frames(value) -> int:
    """--frames: 0 (no videos: before and after only) or a video of 2 to 1000 frames."""
    if value == 0 and not isinstance(value, bool):
        return 0
    return check_int("frames", value, 2, 1000)


def previous_build(out: Path) -> dict | None:
    """The build options card.json at `out` records, or None (no card, or not a card)."""
    try:
        return read_json(out / CARD_NAME).get("build")
    except (SpomError, AttributeError):
        return None


def continuing(build_options: dict, previous: dict, addable: tuple = ()) -> Callable[[dict | None], dict]:
    """resumable_build's key for a build with these options over the `previous` one's: a larger
    `episodes` extends a build, and the `addable` options may be added to one made without them
    (a folder from before they existed); once recorded, they must match."""
    keys = [k for k in {**build_options, **previous} if k != "episodes" and (k not in addable or previous.get(k))]
    return lambda build: {k: (build or {}).get(k) for k in keys}


def _same(build: dict | None) -> dict | None:
    return build


@contextmanager
def resumable_build(out: Path, card: dict, refused: str, link: bool = False,
                    key: Callable[[dict | None], object] = _same) -> Iterator[DatasetWriter]:
    """Open the writer at `out` for the build `card["build"]` describes, then write card.json
    (the card, then the dataset's statistics) before and after the body; the body writes the
    episodes still missing and may add to `card`.

    `out` must be new, empty or a dataset folder (else SpomError); episodes already in it must
    come from the same build: key(the card's previous build options) == key(card["build"]),
    else SpomError "<out>: <refused>". On an error or Ctrl-C what was written is kept and the
    final card is not written."""
    out = Path(out)
    if existing_info(out) and key(previous_build(out)) != key(card["build"]):
        raise SpomError(f"{out}: {refused}")
    writer = DatasetWriter(out, link=link)  # only now: opening removes unfinished episodes
    write_card(out, card)  # the options before the first episode: a resumed build checks them
    with writer:  # flushes on the way out, also on an error or Ctrl-C
        yield writer
    write_card(out, card)
