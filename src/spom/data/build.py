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


def previous_build(out: Path) -> dict | None:
    """The build options card.json at `out` records, or None (no card, or not a card)."""
    try:
        return read_json(out / CARD_NAME).get("build")
    except (SpomError, AttributeError):
        return None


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
