"""Arguments and steps several subcommands share: a dataset to read, a feature cache."""

from __future__ import annotations

import sys

from spom.errors import SpomError


def dataset_args(q) -> None:
    q.add_argument("--data", required=True, help="dataset folder (SP-RT-1 or SP-HSR layout)")
    q.add_argument("--strict", action="store_true", help="malformed episodes are an error")
    q.add_argument("--cache", default=None, help="feature cache folder (default: $SPOM_CACHE or ~/.cache/spom/features)")


def read_data(a):
    """The dataset of --data; skipped malformed episodes are reported on stderr."""
    from spom.data.layout import problems_summary, read_dataset

    ds = read_dataset(a.data, strict=a.strict)
    if ds.problems:
        print(f"{a.data}: {problems_summary(ds)} (--strict makes this an error)", file=sys.stderr)
    return ds


def cache_dir(a):
    from spom.paths import default_cache_dir

    return a.cache or default_cache_dir()


def split_csv(value: str | None) -> list[str] | None:
    return None if value is None else [v.strip() for v in value.split(",") if v.strip()]


def at_least(name: str, value: int, low: int) -> None:
    if value < low:
        raise SpomError(f"{name}: must be at least {low} (got {value})")


def device_args(q) -> None:
    """Where and at which precision the models of a command run (spom.device)."""
    q.add_argument("--device", default="auto", help="auto (CUDA, else MPS, else CPU), cpu, cuda, cuda:N or mps")
    q.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "fp16"],
                   help="autocast of backbones and decoder (fp16 training uses loss scaling)")
