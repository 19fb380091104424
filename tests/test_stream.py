"""Streams (spom.stream), `spom video` and `spom eval --video` (spom.video)."""

import json

import numpy as np
import pytest
from PIL import Image

from spom.cli import main
from spom.data.layout import read_dataset
from spom.errors import SpomError
from spom.stream import Hysteresis, first_alarm, stream_confirm


@pytest.fixture(scope="module")
def predictor(trained_run):
    import spom

    return spom.load(trained_run / "checkpoint", device="cpu")


@pytest.fixture(scope="module")
def frames(synthetic_dataset):
    """A before image and frames drifting from it to a success (top half turning white)."""
    ep = read_dataset(synthetic_dataset).split("test")[1]
    before = np.asarray(Image.open(ep.before).convert("RGB"))
    out = []
    for k in range(6):
        f = before.copy()
        rows = before.shape[0] // 2 * k // 5
        f[:rows] = 255
        out.append(f)
    return ep.instruction, before, out


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# -- the alarm rule ---------------------------------------------------------------------------

def test_hysteresis_fires_at_the_confirm_th_consecutive_frame_and_latches():
    seq = [0.2, 0.8, 0.3, 0.7, 0.9, 0.1, 0.95]
    assert first_alarm(seq, 0.5, 1) == 1
    assert first_alarm(seq, 0.5, 2) == 4  # 0.8 alone is broken by 0.3
    assert first_alarm(seq, 0.5, 3) is None
    assert first_alarm([0.5, 0.5], 0.5, 2) == 1  # at the threshold counts
    assert first_alarm([], 0.5, 1) is None
    h = Hysteresis(0.5, 2)
    assert [h.update(p) for p in seq] == [False, False, False, False, True, True, True]
    assert h.fired_at == 4
    for bad in (0, -1, 1.5, True):
        with pytest.raises(SpomError, match="confirm"):
            Hysteresis(0.5, bad)


def test_stream_confirm_default_and_config():
    assert stream_confirm({}) == 2 and stream_confirm({"stream_confirm": 4}) == 4


# -- streams ------------------------------------------------------------------------------------

def test_stream_push_equals_predict_per_frame(predictor, frames):
    instruction, before, fs = frames
    stream = predictor.stream(instruction, before)
    assert stream.fast and stream.confirm == 2 and stream.threshold == predictor.threshold
    for f in fs:
        p = stream.push(f)
        assert abs(p - predictor.predict(instruction, before, f)) < 1e-5
    assert len(stream.probs) == len(fs)
    assert stream.first_success_frame == first_alarm(stream.probs, predictor.threshold, 2)
    assert stream.alarm == (stream.first_success_frame is not None)


def test_stream_alarm_on_a_scripted_sequence(predictor, frames, monkeypatch):
    """The stream's alarm and first_success_frame over a scripted P(success) sequence."""
    import torch

    instruction, before, _ = frames
    stream = predictor.stream(instruction, before, confirm=3, threshold=0.6)
    scripted = iter([0.1, 0.7, 0.65, 0.2, 0.6, 0.9, 0.61, 0.99])
    monkeypatch.setattr(stream, "_frame_slots", lambda frame: {})
    monkeypatch.setattr(stream, "_logits", lambda after: torch.zeros(1, 2))
    monkeypatch.setattr("spom.stream.probs_from_logits", lambda logits, t: np.array([next(scripted)]))
    seen = []
    for _ in range(8):
        stream.push(None)
        seen.append((stream.alarm, stream.first_success_frame))
    assert [a for a, _ in seen] == [False] * 6 + [True, True]
    assert seen[-1][1] == seen[-2][1] == 6 and stream.probs[0] == 0.1


def test_stream_slow_path_matches_predict(predictor, frames, monkeypatch):
    """The fallback (fine-tuned backbones, NR) is a full pair predict per frame."""
    instruction, before, fs = frames
    stream = predictor.stream(instruction, before, confirm=1)
    stream.fast = False
    for f in fs[:2]:
        assert abs(stream.push(f) - predictor.predict(instruction, before, f)) < 1e-6


def test_stream_bad_inputs(predictor, frames, tmp_path):
    instruction, before, _ = frames
    with pytest.raises(SpomError, match="instruction"):
        predictor.stream("  ", before)
    with pytest.raises(SpomError):
        predictor.stream(instruction, tmp_path / "missing.png")
    with pytest.raises(SpomError, match="confirm"):
        predictor.stream(instruction, before, confirm=0)
