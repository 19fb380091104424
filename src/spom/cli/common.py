"""Arguments and steps several subcommands share: a dataset to read, a feature cache, threads."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from spom.errors import SpomError


def dataset_args(q) -> None:
    q.add_argument("--data", required=True, help="dataset folder (SP-RT-1 or SP-HSR layout)")
    q.add_argument("--strict", action="store_true", help="malformed episodes are an error")
    q.add_argument("--cache", default=None, help="feature cache folder (default: $SPOM_CACHE or ~/.cache/spom/features)")


def runtime_args(q, precision: bool = True) -> None:
    """Where and how the models of a command run: --device, --precision (spom.device) and
    --threads (main() gives torch that many threads, spom.threads, before the command runs)."""
    q.add_argument("--device", default="auto",
                   help="auto (CUDA, else MPS, else CPU), cpu, cuda, cuda:N or mps (default: %(default)s)")
    if precision:
        q.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "fp16"],
                       help="autocast of backbones and decoder (fp16 training uses loss scaling) "
                            "(default: %(default)s)")
    q.add_argument("--threads", type=int, default=None, metavar="N",
                   help="CPU threads for torch (default: the cores free now: CPU affinity and "
                        "cgroup quota, less the cores other processes keep busy)")


def features_in_arg(q) -> None:
    q.add_argument("--features-in", default="auto", choices=["auto", "memory", "disk"],
                   help="where a split's features live while the model reads them: memory, disk (the feature "
                        "store under --cache, read batch by batch: bounded memory at any dataset size) or "
                        "auto (disk when memory would take over a quarter of what is available) "
                        "(default: %(default)s)")


def operating_point_arg(q) -> None:
    q.add_argument("--operating-point", default="default", metavar="NAME",
                   help="how P(success) becomes a decision, chosen on the checkpoint's validation scores: "
                        "default (P >= 0.5), accuracy, precision:X (e.g. precision:0.95), recall:X, "
                        "conformal:A (answers 'unsure' where neither label is certain at level A) or threshold:T "
                        "(default: %(default)s)")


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


def refuse_overwriting_inputs(outputs: dict[str, list], inputs: list) -> None:
    """Outputs never replace what a command reads. outputs: {flag: [its path, the files written
    beside it]}; inputs: files, and folders (the dataset, the frames) nothing may be written
    into. SpomError naming the flag, the output and the input, before anything is written.
    Symlinks are followed."""
    for flag, (given, *beside) in outputs.items():
        for out in map(Path, [given, *beside]):
            what = f"{flag} {given}" + ("" if out == Path(given) else f": its {out.name}")
            real = Path(os.path.realpath(out))
            for inp in map(Path, inputs):
                where = Path(os.path.realpath(inp))
                if real == where:
                    raise SpomError(f"{what} would overwrite the input {inp}; write it elsewhere")
                if where.is_dir() and where in real.parents:
                    raise SpomError(f"{what} would be inside the input folder {inp}; write it elsewhere")


def output_file(flag: str, path) -> Path:
    p = Path(path)
    if p.is_dir():
        raise SpomError(f"{flag} {p}: is a folder; give a file name")
    return p


def checkpoint_inputs(checkpoint) -> list:
    """The checkpoint folder that --checkpoint names, when it is a local one (for
    refuse_overwriting_inputs); a Hub repo id lives in the Hub cache."""
    from spom.model.pretrained import resolve

    return [resolve(checkpoint)] if Path(checkpoint).exists() else []
