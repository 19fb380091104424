"""P(success) over a video: frames of a folder or an mp4 through a FrameStream (spom.stream),
the `spom video` report (JSON + plot), and the `video` part of `spom eval --video`.

Every frame is pushed, the first one included (with no --before it is also the before image, so
its P(success) is the "nothing happened yet" baseline); frame indices count the kept frames.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import torch

from spom.atomic import atomic_write_bytes, atomic_write_json
from spom.data.images import is_image_file
from spom.errors import SpomError
from spom.metrics import png_bytes
from spom.stream import first_alarm

CONFIRMS = (1, 2, 3)  # accuracy_by_confirm


def _av():
    try:
        return importlib.import_module("av")
    except ImportError:
        raise SpomError("reading videos needs 'av': pip install 'spom[robot]'") from None


def folder_frames(folder, fps: float | None = None) -> list[tuple[float | None, Path]]:
    """(time_s, path) of a folder's image files, sorted by name; time_s = index / fps (the rate
    they were taken at) or None without fps."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SpomError(f"{folder}: no such folder")
    paths = sorted(p for p in folder.iterdir() if is_image_file(p))
    if not paths:
        raise SpomError(f"{folder}: no image files (.jpg, .png, ...) in the folder")
    return [(None if fps is None else i / fps, p) for i, p in enumerate(paths)]


def video_frames(path, fps: float | None = None) -> list[tuple[float, np.ndarray]]:
    """(time_s, RGB array) of a video's frames, decoded in order with PyAV; with fps, at most fps
    frames a second (a frame is kept when it reaches the next 1/fps slot)."""
    path = Path(path)
    if not path.is_file():
        raise SpomError(f"{path}: no such video file")
    av = _av()
    out, next_t = [], 0.0
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise SpomError(f"{path}: no video stream")
            stream = container.streams.video[0]
            rate = float(stream.average_rate or stream.guessed_rate or 0) or None
            for i, frame in enumerate(container.decode(stream)):
                t = frame.time if frame.time is not None else (i / rate if rate else float(i))
                if fps is not None and t + 1e-6 < next_t:
                    continue
                out.append((float(t), frame.to_ndarray(format="rgb24")))
                if fps is not None:
                    next_t = (int(t * fps + 1e-6) + 1) / fps
    except SpomError:
        raise
    except Exception as e:  # PyAV raises its own error types for unreadable files
        raise SpomError(f"{path}: cannot decode video ({type(e).__name__}: {e})") from None
    if not out:
        raise SpomError(f"{path}: the video has no frames")
    return out


def run_stream(predictor, instruction: str, before, frames: list, confirm: int | None = None,
               threshold: float | None = None):
    """A FrameStream fed every frame in order."""
    stream = predictor.stream(instruction, before, confirm, threshold)
    for f in frames:
        stream.push(f)
    return stream


def video_result(predictor, instruction: str, frames: list[tuple], before=None,
                 confirm: int | None = None) -> dict:
    """The `spom video` report for (time_s, frame) pairs; before: the first frame by default."""
    stream = run_stream(predictor, instruction, frames[0][1] if before is None else before,
                        [f for _, f in frames], confirm)
    rows = [{"index": i, "time_s": t, "p_success": p} for i, ((t, _), p) in enumerate(zip(frames, stream.probs))]
    return {"instruction": instruction, "frames": rows, "threshold": stream.threshold,
            "operating_point": predictor.operating_point.name,
            "confirm": stream.confirm, "alarm_frame": stream.first_success_frame, "success": stream.alarm,
            "device": predictor.device, "representations": predictor.representations}


def save_video_result(result: dict, path) -> list[Path]:
    """The JSON, and <stem>.png beside it (P over time, threshold, alarm); both atomic."""
    path = Path(path)
    png = path.with_suffix(".png") if path.suffix.lower() != ".png" else path.with_name(path.stem + "_plot.png")
    image = png_bytes(_plot(result))  # drawn before anything is written
    atomic_write_json(path, result)
    atomic_write_bytes(png, image)
    return [path, png]


def _plot(result: dict):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = result["frames"]
    timed = all(r["time_s"] is not None for r in rows)
    x = [r["time_s"] if timed else r["index"] for r in rows]
    fig = Figure(figsize=(6, 3.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot(x, [r["p_success"] for r in rows], marker="o", ms=3, label="P(success)")
    ax.axhline(result["threshold"], color="tab:gray", ls="--", label=f"threshold {result['threshold']:.2f}")
    if result["alarm_frame"] is not None:
        at = x[result["alarm_frame"]]
        ax.axvline(at, color="tab:red", label=f"alarm (confirm {result['confirm']})")
        ax.plot([at], [rows[result["alarm_frame"]]["p_success"]], "v", color="tab:red", ms=9)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("time (s)" if timed else "frame")
    ax.set_ylabel("P(success)")
    ax.set_title(result["instruction"][:70])
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig


# -- spom eval --video ---------------------------------------------------------------------------

def video_metrics(sequences: list, labels: list[bool], success_frames: list, threshold: float,
                  confirm: int) -> dict:
    """Episode-level stream metrics from per-episode P(success) sequences (one per frame).

    episode_accuracy: the final decision (alarm fired) against the label. delay: alarm frame −
    success_frame over successful episodes with a success_frame whose alarm fired (median, p90;
    None when there are none). false_alarm_rate: episodes with an alarm in a failed episode, or
    before success_frame in a successful one, over all episodes."""
    n = len(sequences)

    def accuracy(k):
        fired = [first_alarm(s, threshold, k) is not None for s in sequences]
        return float(np.mean([f == bool(y) for f, y in zip(fired, labels)])) if n else None

    alarms = [first_alarm(s, threshold, confirm) for s in sequences]
    delays, false = [], 0
    for at, y, sf in zip(alarms, labels, success_frames):
        if at is None:
            continue
        if not y:
            false += 1
        elif sf is not None:
            delays.append(at - int(sf))
            false += at < int(sf)
    return {"episode_accuracy": accuracy(confirm),
            "delay_frames_median": float(np.median(delays)) if delays else None,
            "delay_frames_p90": float(np.percentile(delays, 90)) if delays else None,
            "false_alarm_rate": false / n if n else None, "n": n, "confirm": confirm,
            "n_delays": len(delays), "accuracy_by_confirm": {k: accuracy(k) for k in CONFIRMS}}


def frame_table(pool, episode, cache=None):
    """The features of each of an episode's frames as the after image (before = its before
    image), in one batch through the feature cache."""
    from spom.representation.assemble import build_features

    n = len(episode.frames)
    return build_features(pool, [episode.instruction] * n, [episode.before] * n, list(episode.frames),
                          cache=cache, progress=False)


def frame_probs(model, pool, temperature: float, episode, cache=None, precision: str = "fp32") -> np.ndarray:
    """P(success) of each of an episode's frames: the probabilities a stream gives, frame by frame."""
    from spom.train import predict_logits, probs_from_logits

    return probs_from_logits(predict_logits(model, frame_table(pool, episode, cache), precision=precision), temperature)


def episode_sequences(model, pool, temperature: float, episodes, cache=None, precision: str = "fp32",
                      progress: bool = False) -> tuple[list, list[np.ndarray]]:
    """(episodes with frames, their per-frame P(success))."""
    from tqdm.auto import tqdm

    with_frames = [e for e in episodes if e.frames]
    with torch.inference_mode():
        seqs = [frame_probs(model, pool, temperature, e, cache, precision)
                for e in tqdm(with_frames, desc="video", unit="episode", disable=None if progress else True,
                              leave=False)]
    return with_frames, seqs


def choose_confirm(sequences, labels, success_frames, threshold: float, confirms=range(1, 6)) -> dict:
    """The stream's alarm rule chosen on (validation) videos: the confirm with the best episode
    accuracy, then the fewest false alarms, then the smallest (the earliest alarm)."""
    scored = {k: video_metrics(sequences, labels, success_frames, threshold, k) for k in confirms}
    best = min(confirms, key=lambda k: (-scored[k]["episode_accuracy"], scored[k]["false_alarm_rate"], k))
    return {"confirm": best, "n": len(sequences), "threshold": threshold,
            "by_confirm": {k: {m: scored[k][m] for m in ("episode_accuracy", "false_alarm_rate")} for k in confirms}}


def video_report(predictor, episodes, confirm: int | None = None, cache=None, progress: bool = False) -> dict:
    """The stream metrics over each episode's frames (before = its before image), at the
    predictor's threshold; episodes without frames are skipped and counted (skipped_no_frames)."""
    from spom.stream import stream_confirm

    confirm = stream_confirm(predictor.config) if confirm is None else confirm
    with_frames, sequences = episode_sequences(predictor.model, predictor.pool, predictor.temperature, episodes,
                                               cache, predictor.precision, progress)
    report = video_metrics(sequences, [e.label for e in with_frames],
                           [e.extra.get("success_frame") for e in with_frames], predictor.threshold, confirm)
    return {**report, "skipped_no_frames": len(episodes) - len(with_frames)}
