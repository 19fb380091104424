"""`spom video`: P(success) of every frame of a folder or a video, with the stream's alarm."""

from __future__ import annotations

from pathlib import Path

from spom.cli import common
from spom.cli.common import operating_point_arg, runtime_args
from spom.errors import SpomError


def register(sub) -> None:
    v = sub.add_parser("video", help="P(success) over the frames of a folder or a video (with a success alarm)")
    v.add_argument("--checkpoint", required=True, help="checkpoint or run folder, or a Hugging Face repo id")
    v.add_argument("--instruction", required=True, help="what the robot was told to do")
    src = v.add_mutually_exclusive_group(required=True)
    src.add_argument("--frames", default=None, help="folder of frames (image files, sorted by name)")
    src.add_argument("--video", default=None, help="video file (mp4 ...; needs PyAV: pip install 'spom[robot]')")
    v.add_argument("--fps", type=float, default=None,
                   help="video: keep at most N frames a second; folder: the rate the frames were taken at "
                        "(default: every frame; folder frames untimed)")
    v.add_argument("--before", default=None, help="before image (default: the first frame)")
    v.add_argument("--confirm", type=int, default=None,
                   help="consecutive frames at or above the threshold for the alarm "
                        "(default: the checkpoint's stream_confirm, else 2)")
    v.add_argument("--out", required=True, help="report JSON (the plot is written next to it, .png)")
    operating_point_arg(v)
    runtime_args(v)
    v.set_defaults(func=run)


def run(a) -> None:
    from spom.predict import Predictor
    from spom.video import folder_frames, save_video_result, video_frames, video_result

    if not a.instruction.strip():
        raise SpomError("--instruction: empty or whitespace-only instruction")
    if a.fps is not None and not a.fps > 0:
        raise SpomError(f"--fps: must be positive (got {a.fps})")
    if a.confirm is not None:
        common.at_least("--confirm", a.confirm, 1)
    if a.before is not None and not Path(a.before).is_file():
        raise SpomError(f"--before {a.before}: no such file")
    out = common.output_file("--out", a.out)
    # the plot, named as save_video_result names it
    png = out.with_suffix(".png") if out.suffix.lower() != ".png" else out.with_name(out.stem + "_plot.png")
    inputs = [a.frames or a.video, *([a.before] if a.before else []), *common.checkpoint_inputs(a.checkpoint)]
    common.refuse_overwriting_inputs({"--out": [out, png]}, inputs)
    frames = folder_frames(a.frames, a.fps) if a.frames is not None else video_frames(a.video, a.fps)
    pred = Predictor.load(a.checkpoint, a.device, a.precision, a.operating_point)
    result = video_result(pred, a.instruction, frames, a.before, a.confirm)
    files = save_video_result(result, a.out)
    alarm = result["alarm_frame"]
    when = "no success alarm" if alarm is None else f"success alarm at frame {alarm}" + (
        "" if result["frames"][alarm]["time_s"] is None else f" ({result['frames'][alarm]['time_s']:.2f} s)")
    print(f"{len(result['frames'])} frames, {when} (threshold {result['threshold']:.3f}, operating point "
          f"{result['operating_point']}, confirm {result['confirm']}); device: {result['device']}")
    print("wrote " + ", ".join(str(f) for f in files))
