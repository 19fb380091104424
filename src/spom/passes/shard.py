"""Which episodes a pass works on: the selected splits, one shard of them, in chunks.

A shard is a contiguous slice by position: the episodes of the selected splits in the dataset's
order (splits train, valid, test; episodes sorted by number within a split, as read_dataset lists
them), shard I of N holding positions [⌊I·n/N⌋, ⌊(I+1)·n/N⌋). So the N shards cover every episode
exactly once whatever n is, differ in size by at most one, and label files of shards 0..N-1
concatenated in order are the single pass's file byte for byte. Every shard of a job must read
the same dataset with the same --splits (the position depends on the whole list).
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


def shard_slice(items: list, index: int, count: int) -> list:
    """The index-th of count contiguous, near-equal slices of items."""
    n = len(items)
    return items[index * n // count:(index + 1) * n // count]


def selected_episodes(ds, splits: list[str] | None, shard: tuple[int, int] = (0, 1)) -> list:
    """The episodes of `splits` (default: all the dataset has), in dataset order, then the shard."""
    names = splits or list(ds.splits)
    episodes = [e for s in dict.fromkeys(names) for e in ds.split(s)]  # an unknown split: one line
    return shard_slice(episodes, *shard)


def chunked(items: list, size: int) -> list[list]:
    return [items[i:i + size] for i in range(0, len(items), size)]
