"""Streams (spom.stream), `spom video` and `spom eval --video` (spom.video)."""

import json

import numpy as np
import pytest
from PIL import Image

from spom.data.layout import read_dataset
from spom.errors import SpomError
from spom.stream import Hysteresis, first_alarm, stream_confirm
from conftest import run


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
    chosen = predictor.config["stream_confirm"]  # on the validation episodes' frames
    assert predictor.config["stream_validation"]["confirm"] == chosen
    assert stream.fast and stream.confirm == chosen and stream.threshold == predictor.threshold
    for f in fs:
        p = stream.push(f)
        assert abs(p - predictor.predict(instruction, before, f)) < 1e-5
    assert len(stream.probs) == len(fs)
    assert stream.first_success_frame == first_alarm(stream.probs, predictor.threshold, chosen)
    assert stream.alarm == (stream.first_success_frame is not None)


def test_batched_frame_probs_equal_a_stream(predictor, frames):
    """eval --video and the choice of confirm score every frame in one batch: the probabilities a
    stream gives frame by frame."""
    from spom.data.episode import Episode
    from spom.video import frame_probs

    instruction, before, fs = frames
    ep = Episode(id="e", instruction=instruction, before=before, after=fs[-1], label=True, split="test",
                 extra={}, frames=list(fs))
    batched = frame_probs(predictor.model, predictor.pool, predictor.temperature, ep)
    stream = predictor.stream(instruction, before)
    np.testing.assert_allclose(batched, [stream.push(f) for f in fs], atol=1e-5)


def test_choose_confirm_prefers_accuracy_then_fewer_false_alarms():
    from spom.video import choose_confirm

    # A one-frame blip in the failure: confirm 1 raises a false alarm, 2 does not, 3 misses the success.
    seqs = [[0.1, 0.9, 0.2, 0.1], [0.1, 0.2, 0.8, 0.9]]
    chosen = choose_confirm(seqs, [False, True], [None, 2], 0.5, confirms=(1, 2, 3))
    assert chosen["confirm"] == 2 and chosen["by_confirm"][1]["false_alarm_rate"] == 0.5
    assert chosen["by_confirm"][3]["episode_accuracy"] == 0.5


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


# -- spom video ---------------------------------------------------------------------------------

VIDEO_KEYS = {"instruction", "frames", "threshold", "confirm", "alarm_frame", "success", "device",
              "representations", "operating_point"}


def _check_video_report(out, n_frames, timed):
    r = json.loads(out.read_text())
    assert set(r) == VIDEO_KEYS and len(r["frames"]) == n_frames
    assert [f["index"] for f in r["frames"]] == list(range(n_frames))
    assert all(set(f) == {"index", "time_s", "p_success"} and 0 <= f["p_success"] <= 1 for f in r["frames"])
    assert all((f["time_s"] is not None) == timed for f in r["frames"])
    probs = [f["p_success"] for f in r["frames"]]
    assert r["alarm_frame"] == first_alarm(probs, r["threshold"], r["confirm"])
    assert r["success"] == (r["alarm_frame"] is not None)
    assert Image.open(out.with_suffix(".png")).size[0] > 100
    return r


def test_video_on_a_frames_folder(trained_run, predictor, frames, tmp_path, capsys):
    instruction, before, fs = frames
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(fs):
        Image.fromarray(f).save(folder / f"{i:03d}.png")
    Image.fromarray(before).save(tmp_path / "before.png")
    out = tmp_path / "out" / "video.json"
    code, stdout, err = run(capsys, "video", "--checkpoint", trained_run, "--instruction", instruction,
                            "--frames", folder, "--before", tmp_path / "before.png", "--out", out,
                            "--confirm", 1, "--device", "cpu")
    assert code == 0, err
    assert "frames" in stdout and "wrote" in stdout
    r = _check_video_report(out, len(fs), timed=False)
    assert r["confirm"] == 1 and r["instruction"] == instruction
    for row, f in zip(r["frames"], fs):  # PNG frames are lossless: the same as predict on the arrays
        assert abs(row["p_success"] - predictor.predict(instruction, before, f)) < 1e-5


def test_video_on_an_mp4(trained_run, frames, tmp_path, capsys):
    pytest.importorskip("av")
    from formats import encode_mp4

    instruction, _, fs = frames
    fs = [np.ascontiguousarray(f[:, :, :]) for f in fs for _ in range(2)]  # 12 frames at 4 fps: 3 s
    encode_mp4(tmp_path / "clip.mp4", fs, 4)
    out = tmp_path / "v.json"
    code, _, err = run(capsys, "video", "--checkpoint", trained_run, "--instruction", instruction,
                       "--video", tmp_path / "clip.mp4", "--out", out, "--device", "cpu")
    assert code == 0, err
    r = _check_video_report(out, 12, timed=True)
    confirm = json.loads((trained_run / "checkpoint" / "config.json").read_text())["stream_confirm"]
    assert r["confirm"] == confirm and r["frames"][1]["time_s"] == pytest.approx(0.25)
    code, _, err = run(capsys, "video", "--checkpoint", trained_run, "--instruction", instruction,
                       "--video", tmp_path / "clip.mp4", "--out", out, "--fps", 2, "--device", "cpu")
    assert code == 0, err
    r = _check_video_report(out, 6, timed=True)
    assert [f["time_s"] for f in r["frames"]] == pytest.approx([0, 0.5, 1, 1.5, 2, 2.5])


def test_video_bad_inputs_one_line_nothing_written(trained_run, frames, tmp_path, capsys):
    instruction, before, _ = frames
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "broken.mp4").write_bytes(b"not a video at all")
    bad_frames = tmp_path / "bad"
    bad_frames.mkdir()
    (bad_frames / "000.png").write_bytes(b"not a png")
    out = tmp_path / "out" / "r.json"
    base = ["video", "--checkpoint", trained_run, "--out", out, "--device", "cpu"]
    cases = [(["--instruction", instruction, "--frames", empty], "no image files"),
             (["--instruction", instruction, "--frames", tmp_path / "nope"], "no such folder"),
             (["--instruction", instruction, "--video", tmp_path / "broken.mp4"], "cannot decode video"),
             (["--instruction", instruction, "--video", tmp_path / "none.mp4"], "no such video file"),
             (["--instruction", "  ", "--frames", empty], "empty"),
             (["--instruction", instruction, "--frames", bad_frames], "000.png"),
             (["--instruction", instruction, "--frames", bad_frames, "--confirm", 0], "--confirm")]
    for args, words in cases:
        code, stdout, err = run(capsys, *base, *args)
        assert code == 2 and words in err and len(err.strip().splitlines()) == 1, (args, err)
        assert not (tmp_path / "out").exists()


def test_video_without_av_says_how_to_install(monkeypatch, tmp_path):
    import builtins

    from spom.video import video_frames

    real = builtins.__import__

    def no_av(name, *args, **kwargs):
        if name == "av":
            raise ImportError("no av")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_av)
    monkeypatch.delitem(__import__("sys").modules, "av", raising=False)
    (tmp_path / "a.mp4").write_bytes(b"x")
    with pytest.raises(SpomError, match=r"pip install 'spom\[robot\]'"):
        video_frames(tmp_path / "a.mp4")


# -- spom eval --video --------------------------------------------------------------------------

def test_video_metrics_on_constructed_sequences():
    from spom.video import video_metrics

    seqs = [[0.1, 0.2, 0.8, 0.9, 0.9],  # success at 2: alarm (confirm 2) at 3 → delay 1
            [0.1, 0.9, 0.9, 0.2, 0.9, 0.9],  # success at 4: alarm at 2 → early (false alarm), delay -2
            [0.2, 0.3, 0.1, 0.9, 0.4],  # success at 1, never confirmed: missed (wrong with confirm 2)
            [0.1, 0.7, 0.8, 0.2],  # failed episode, alarm at 2: false alarm
            [0.1, 0.2, 0.3, 0.1],  # failed episode, no alarm: right
            [0.6, 0.1, 0.7, 0.1, 0.9, 0.95]]  # success at 3 → alarm at 5, delay 2
    labels = [True, True, True, False, False, True]
    sf = [2, 4, 1, None, None, 3]
    r = video_metrics(seqs, labels, sf, 0.5, 2)
    assert r["n"] == 6 and r["confirm"] == 2 and r["n_delays"] == 3
    assert r["episode_accuracy"] == pytest.approx(4 / 6)  # right: 0, 1, 4, 5
    assert r["delay_frames_median"] == 1.0
    assert r["delay_frames_p90"] == pytest.approx(np.percentile([1, -2, 2], 90))
    assert r["false_alarm_rate"] == pytest.approx(2 / 6)
    # confirm 1: all but 4 alarm → right 0, 1, 2, 4, 5; confirm 3: only 0 alarms → right 0, 3, 4
    assert r["accuracy_by_confirm"] == {1: pytest.approx(5 / 6), 2: pytest.approx(4 / 6),
                                        3: pytest.approx(3 / 6)}
    empty = video_metrics([], [], [], 0.5, 2)
    assert empty["n"] == 0 and empty["delay_frames_median"] is None and empty["episode_accuracy"] is None


def test_eval_video_report(trained_run, tmp_path, capsys):
    from conftest import make_images
    from spom.data.layout import DatasetWriter
    from spom.video import video_report

    rng = np.random.default_rng(3)
    root = tmp_path / "data"
    with DatasetWriter(root) as w:
        for i in range(5):
            success = i % 2 == 0
            before, after = make_images(rng, success)
            fs = [before, before, after, after] if success else [before] * 4
            extra = {"task": "drawer-open", "success_frame": 2 if success else None}
            w.write(f"episode{i}", "test", "open the drawer", before, after, success, extra,
                    frames=fs if i < 4 else ())  # the last one has no frames: skipped
    report = tmp_path / "r.json"
    code, out, err = run(capsys, "eval", "--checkpoint", trained_run, "--data", root, "--report", report,
                         "--cache", tmp_path / "cache", "--video", "--confirm", 1, "--device", "cpu")
    assert code == 0, err
    assert "video: episode accuracy" in out
    v = json.loads(report.read_text())["video"]
    assert {"episode_accuracy", "delay_frames_median", "delay_frames_p90", "false_alarm_rate", "n",
            "confirm", "accuracy_by_confirm", "skipped_no_frames"} <= set(v)
    assert v["n"] == 4 and v["skipped_no_frames"] == 1 and v["confirm"] == 1
    assert set(v["accuracy_by_confirm"]) == {"1", "2", "3"}
    assert v["accuracy_by_confirm"]["1"] == v["episode_accuracy"]
    # The same figures as the report function over the streams' own probabilities.
    import spom

    pred = spom.load(trained_run / "checkpoint", device="cpu")
    eps = read_dataset(root).split("test")
    direct = video_report(pred, eps, 1)
    assert json.loads(json.dumps(direct)) == v
    code, _, err = run(capsys, "eval", "--checkpoint", trained_run, "--data", root, "--report",
                       tmp_path / "x.json", "--video", "--no-labels", "--device", "cpu")
    assert code == 2 and "--video" in err and not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("change", [{"attention": "self"}, {"variant": "after_only"}, {"variant": "single_stream"},
                                    {"explicit_difference": False}])
def test_stream_equals_predict_for_other_decoders(predictor, frames, change):
    """Decoders without the cached-memory path (self-attention, other variants) and without the
    explicit difference: random weights on the checkpoint's layout, push == predict."""
    import dataclasses

    import torch

    from spom.model.repformer import LambdaRepformer
    from spom.predict import Predictor

    torch.manual_seed(0)
    model = LambdaRepformer(dataclasses.replace(predictor.model.cfg, **change), predictor.model.layout).eval()
    model.config = predictor.config
    other = Predictor(model)
    instruction, before, fs = frames
    stream = other.stream(instruction, before)
    for f in fs[:3]:
        assert abs(stream.push(f) - other.predict(instruction, before, f)) < 1e-5
