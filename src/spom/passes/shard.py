"""Which episodes a pass works on: the selected splits, cut into chunks, one shard of the chunks.

The selected episodes are taken in the dataset's order (splits as given, default train, valid,
test; episodes sorted by number within a split, as read_dataset lists them) and cut into chunks
of --batch episodes. Shard I of N is a contiguous run of whole chunks: chunks [⌊I·C/N⌋,
⌊(I+1)·C/N⌋) of the C chunks. So the N shards cover every episode exactly once, differ by at
most one chunk, and compute exactly the chunks (hence the batches, hence the bytes) of the
single pass: label files of shards 0..N-1 concatenated in order are its file byte for byte.
Every shard of a job must read the same dataset with the same --splits and --batch (a position
depends on the whole list); a shard may hold nothing when N exceeds C.
"""

from __future__ import annotations

import re

from spom.errors import SpomError


def parse_shard(spec: str | None) -> tuple[int, int]:
    """'2/8' → (2, 8); None → (0, 1), the whole; a one-line SpomError unless 0 ≤ I < N."""
    if spec is None:
        return 0, 1
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(spec))
    if not m:
        raise SpomError(f"--shard {spec!r}: expected I/N, e.g. 0/4 (shard I of N, counted from 0)")
    i, n = int(m.group(1)), int(m.group(2))
    if n < 1 or i >= n:
        raise SpomError(f"--shard {spec}: need 0 <= I < N (got I={i}, N={n})")
    return i, n


def shard_range(n_chunks: int, index: int, count: int) -> range:
    """The chunk indices of shard index of count: contiguous, near-equal, covering 0..n-1 once."""
    return range(index * n_chunks // count, (index + 1) * n_chunks // count)


def selected_episodes(ds, splits: list[str] | None) -> list:
    """The episodes of `splits` (default: all the dataset has), in dataset order."""
    return [e for s in dict.fromkeys(splits or list(ds.splits)) for e in ds.split(s)]  # an unknown split: one line


def chunked(items: list, size: int) -> list[list]:
    return [items[i:i + size] for i in range(0, len(items), size)]
