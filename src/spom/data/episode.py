"""One success-prediction sample: an instruction, a before and an after image, a label."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Episode:
    id: str  # folder name, e.g. "episode12"
    instruction: str
    before: Path
    after: Path
    label: bool | None  # None: unlabelled (predict only)
    split: str | None = None
    # Every other info-entry field (task, failure_mode, seed, success_frame, source, ...),
    # kept as read so a round trip loses nothing.
    extra: dict = field(default_factory=dict)
    frames: list[Path] = field(default_factory=list)  # optional evenly spaced video frames

    @property
    def task(self) -> str | None:
        return self.extra.get("task")

    @property
    def failure_mode(self) -> str | None:
        return self.extra.get("failure_mode")
