"""P(success) over a live stream of frames: `spom.load(ckpt).stream(instruction, before)`.

The before image and the instruction do not change while a robot acts, so a `FrameStream`
encodes them once: the before image's slots, the instruction's language tokens and the model's
`context` of them (for the cross-attention decoder, the encoder memories of λ(before) and of the
instruction). Each `push(frame)` then encodes the pushed frame alone and runs the model's
`decide`: the same operations as `Predictor.predict(instruction, before, frame)`, so the same
probability.

Models whose pushed frame needs more than its own features fall back to a full pair predict per
frame (same probabilities, no saving): fine-tuned backbones (layout.fine_tuned: before and after
pixels go through the backbone together) and NR sources (each frame's narrative). The
self-attention decoder reuses the before / language features but runs its whole stages per
frame (it has no memory to keep).

A success alarm fires at the `confirm`-th consecutive frame at or above the threshold
(hysteresis: one noisy frame does not stop a robot), and stays up.
"""

from __future__ import annotations

import numpy as np
import torch

from spom.data.images import load_rgb
from spom.device import autocast
from spom.errors import SpomError
from spom.representation.assemble import build_features, image_slots
from spom.train import on_device, probs_from_logits

DEFAULT_CONFIRM = 2


class Hysteresis:
    """The alarm rule alone: fires at the `confirm`-th consecutive value >= threshold."""

    def __init__(self, threshold: float, confirm: int = DEFAULT_CONFIRM):
        if not isinstance(confirm, (int, np.integer)) or isinstance(confirm, bool) or confirm < 1:
            raise SpomError(f"confirm: must be an integer of at least 1 (got {confirm!r})")
        if not 0.0 <= float(threshold) <= 1.0:
            raise SpomError(f"threshold: must be in [0, 1] (got {threshold!r})")
        self.threshold, self.confirm = float(threshold), int(confirm)
        self.run = 0  # consecutive values at or above the threshold, up to now
        self.count = 0  # values seen
        self.fired_at: int | None = None

    def update(self, p: float) -> bool:
        """Feed the next value; returns whether the alarm is up (latched once fired)."""
        self.run = self.run + 1 if p >= self.threshold else 0
        if self.fired_at is None and self.run >= self.confirm:
            self.fired_at = self.count
        self.count += 1
        return self.fired_at is not None


def first_alarm(probs, threshold: float, confirm: int = DEFAULT_CONFIRM) -> int | None:
    """Index of the value at which the alarm fires over a whole sequence, or None."""
    h = Hysteresis(threshold, confirm)
    for p in probs:
        if h.update(float(p)):
            break
    return h.fired_at


def stream_confirm(config: dict) -> int:
    """The checkpoint's `stream_confirm`, else DEFAULT_CONFIRM."""
    value = config.get("stream_confirm")
    return DEFAULT_CONFIRM if value is None else int(value)


class FrameStream:
    """Created by `Predictor.stream`; see the module docstring."""

    def __init__(self, predictor, instruction: str, before, confirm: int | None = None,
                 threshold: float | None = None, narrative_before: str | None = None):
        self.predictor = predictor
        self.instruction = instruction
        self.threshold = predictor.threshold if threshold is None else float(threshold)
        self.confirm = stream_confirm(predictor.config) if confirm is None else confirm
        self._alarm = Hysteresis(self.threshold, self.confirm)
        self.probs: list[float] = []
        self.narrative_before = narrative_before
        model, rep = predictor.model, predictor.preset.representation
        self.fast = not model.layout.fine_tuned and not rep.nr
        if not isinstance(instruction, str) or not instruction.strip():
            raise SpomError("instruction: empty or whitespace-only instruction")
        self.before = load_rgb(before, "before image")  # a bad image fails here, not at a push
        if self.fast:
            self._prepare()

    # -- the parts computed once ------------------------------------------------------------
    def _prepare(self) -> None:
        pred, model = self.predictor, self.predictor.model
        with torch.inference_mode():
            # The before image and the instruction through the very path predict takes (the
            # before image also stands in as an after image, whose slots are dropped).
            table = build_features(pred.pool, [self.instruction], [self.before], [self.before], progress=False)
            model.eval()
            before, _, texts, mask = on_device(table.batch(torch.arange(1)), model.device)
            with autocast(model.device, pred.precision):
                self._context = model.context(before, texts, mask, memories=True)

    def _frame_slots(self, frame) -> dict[str, torch.Tensor]:
        """The pushed frame's slots, through the very path predict's features take."""
        image = load_rgb(frame, f"frame {len(self.probs)}")
        return image_slots(self.predictor.pool, [image], None, False, "frame")

    def _logits(self, after: dict) -> torch.Tensor:
        model = self.predictor.model
        after = {k: v.to(model.device) for k, v in after.items()}
        with autocast(model.device, self.predictor.precision):
            return model.decide(self._context, after)

    # -- per frame -------------------------------------------------------------------------
    def push(self, frame, narrative: str | None = None) -> float:
        """P(success) of `frame` as the after image (a path, PIL image or array); narrative:
        the frame's narrative text, for NR models without a narrator."""
        pred = self.predictor
        if self.fast:
            with torch.inference_mode():
                logits = self._logits(self._frame_slots(frame))
            p = float(probs_from_logits(logits.float().cpu(), pred.temperature)[0])
        else:
            p = pred.predict(self.instruction, self.before, frame, self.narrative_before, narrative)
        self.probs.append(p)
        self._alarm.update(p)
        return p

    @property
    def alarm(self) -> bool:
        return self._alarm.fired_at is not None

    @property
    def first_success_frame(self) -> int | None:
        """Index (0 = the first pushed frame) of the frame at which the alarm fired, or None."""
        return self._alarm.fired_at

    def __len__(self) -> int:
        return len(self.probs)
