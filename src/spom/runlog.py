"""What a training run tells the person watching it.

Messages go through the `spom` logger (logging.getLogger("spom")): robot code can silence or
redirect them; the CLI prints INFO and above to stdout (`--quiet`: warnings only,
`--log-level`). Every epoch of every model is appended to RUN/metrics.jsonl (loss, validation
accuracy, learning rate, seconds) as it ends, and, with `--log-to tensorboard` (the optional
`tensorboard` extra), written to RUN/tensorboard/ as well.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from spom.errors import SpomError

log = logging.getLogger("spom")
SINKS = ("tensorboard",)


class _Stdout(logging.StreamHandler):
    """Writes to whatever sys.stdout is when a message comes (it may have been replaced since)."""

    @property
    def stream(self):
        return sys.stdout

    @stream.setter
    def stream(self, _):
        pass


def configure(level: str = "INFO") -> None:
    """The CLI's logging: plain messages on stdout, at `level` and above."""
    numeric = logging.getLevelName(level.upper())
    if not isinstance(numeric, int):
        raise SpomError(f"--log-level {level!r}: expected DEBUG, INFO, WARNING or ERROR")
    for h in list(log.handlers):
        if getattr(h, "_spom_cli", False):
            log.removeHandler(h)
    handler = _Stdout()
    handler.setFormatter(logging.Formatter("%(message)s"))
    handler._spom_cli = True
    log.addHandler(handler)
    log.setLevel(numeric)
    log.propagate = False


class EpochLog:
    """RUN/metrics.jsonl, one JSON object an epoch, flushed as written (a run can be watched
    with `tail -f`); optionally TensorBoard scalars too."""

    def __init__(self, run: Path, sinks=()):
        unknown = [s for s in sinks if s not in SINKS]
        if unknown:
            raise SpomError(f"--log-to {unknown[0]!r}: expected one of {', '.join(SINKS)}")
        self.tensorboard = None
        if "tensorboard" in sinks:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise SpomError("--log-to tensorboard needs TensorBoard: pip install 'spom[tensorboard]'") from None
            self.tensorboard = SummaryWriter(str(run / "tensorboard"))
        run.mkdir(parents=True, exist_ok=True)
        self.path = run / "metrics.jsonl"
        self._file = open(self.path, "w", encoding="utf-8")  # a new run starts a new log

    def writer(self, model: str, seed: int):
        """The on_epoch callback of one model (spom.train.fit)."""
        def write(record: dict) -> None:
            row = {"model": model, "seed": seed, **record}
            self._file.write(json.dumps(row) + "\n")
            self._file.flush()
            if self.tensorboard is not None:
                for key in ("loss", "valid_accuracy", "lr", "seconds"):
                    self.tensorboard.add_scalar(f"{model}/seed{seed}/{key}", record[key], record["epoch"])
        return write

    def close(self) -> None:
        self._file.close()
        if self.tensorboard is not None:
            self.tensorboard.close()
