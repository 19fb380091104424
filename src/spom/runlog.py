"""What a training run tells the person watching it.

Messages go through the `spom` logger (logging.getLogger("spom")): robot code can silence or
redirect them; the CLI prints INFO and above to stdout (`--quiet`: warnings only,
`--log-level`). Every epoch of every model is appended to RUN/metrics.jsonl (loss, validation
accuracy, learning rate, seconds) as it ends, and, with `--log-to tensorboard` (the optional
`tensorboard` extra), written to RUN/tensorboard/ as well.
"""

from __future__ import annotations

import io
import json
import logging
import os
import socket
import sys
import time
from pathlib import Path

from spom.atomic import writing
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
        self.tensorboard = EventFile(run / "tensorboard") if "tensorboard" in sinks else None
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
                self.tensorboard.scalars({f"{model}/seed{seed}/{key}": record[key]
                                          for key in ("loss", "valid_accuracy", "lr", "seconds")}, record["epoch"])
        return write

    def close(self) -> None:
        self._file.close()
        if self.tensorboard is not None:
            self.tensorboard.close()


class EventFile:
    """A TensorBoard event file in `folder`, its records written by this thread as they come, so
    a full disk is a SpomError naming the file where it happens. (torch's SummaryWriter writes from
    a thread of its own: there a full disk printed that thread's traceback, and the error came
    out of a later call, where it was taken for metrics.jsonl's.)"""

    def __init__(self, folder: Path):
        try:
            from tensorboard.compat.proto.event_pb2 import Event
            from tensorboard.compat.proto.summary_pb2 import Summary
            from tensorboard.summary.writer.record_writer import RecordWriter
        except ImportError:
            raise SpomError("--log-to tensorboard needs TensorBoard: pip install 'spom[tensorboard]'") from None
        self._event, self._summary, self._record_writer = Event, Summary, RecordWriter
        # TensorBoard finds a run's files by this name (as torch's FileWriter makes it)
        self.path = folder / f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}.0"
        with writing(self.path):
            folder.mkdir(parents=True, exist_ok=True)
            for old in folder.glob("events.out.tfevents.*"):  # a new run starts a new log, as metrics.jsonl
                if old.is_file():
                    old.unlink()
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._write([Event(wall_time=time.time(), file_version="brain.Event:2")])

    def scalars(self, values: dict, step: int) -> None:
        now = time.time()
        self._write([self._event(wall_time=now, step=step,
                                 summary=self._summary(value=[self._summary.Value(tag=tag, simple_value=float(v))]))
                     for tag, v in values.items()])

    def _write(self, events) -> None:
        buf = io.BytesIO()
        records = self._record_writer(buf)  # frames each record: length, CRCs
        for event in events:
            records.write(event.SerializeToString())
        data = memoryview(buf.getvalue())
        with writing(self.path):
            while data:
                data = data[os.write(self._fd, data):]

    def close(self) -> None:
        os.close(self._fd)
