"""Stream cost per frame against a full pair predict: a real offline-preset checkpoint.

A checkpoint from train_run (offline preset, 1 epoch, small synthetic dataset, 224×224 photo-like
images); one before image and a sequence of frames (arrays, as a camera gives them).
    full pair   Predictor.predict(instruction, before, frame): both images and the instruction
                encoded, the whole decoder
    per frame   FrameStream.push(frame): the frame encoded, the decoder's two decoder passes
                (before image, instruction and their encoder memories computed once)
Timed alternately, frame by frame, in the same process; medians. The last line is the ratio.
torch threads: $SPOM_THREADS, else the cores free now (spom.threads.set_threads, as the CLI).

    python benchmarks/bench_stream.py [--quick]
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import median, parse_args, percentile, photo_like, report, synthetic_dataset, timed


def main():
    args = parse_args(__doc__.splitlines()[0])
    started = time.perf_counter()
    from spom.threads import set_threads

    set_threads()  # as the CLI does: $SPOM_THREADS, else the cores free now
    import spom
    from spom.data.layout import read_dataset
    from spom.experiment import train_run
    from spom.presets import get_preset

    quick = args.quick
    with tempfile.TemporaryDirectory(prefix="spom-bench-stream-") as tmp:
        tmp = Path(tmp)
        counts = {"train": 8, "valid": 4} if quick else {"train": 32, "valid": 16}
        ds = read_dataset(synthetic_dataset(tmp / "data", counts))
        p = get_preset("offline")
        preset = dataclasses.replace(p, train=dataclasses.replace(p.train, epochs=1))
        train_run(ds, tmp / "run", preset, cache_dir=tmp / "cache", progress=False)
        pred = spom.load(tmp / "run", device="cpu")

    rng = np.random.default_rng(0)
    instruction = "open the drawer"
    before = photo_like(rng)
    n = 6 if quick else 40
    frames = [photo_like(rng) for _ in range(n)]
    setup_s, stream = timed(pred.stream, instruction, before)
    pred.predict(instruction, before, frames[0])  # warm-up, both paths
    stream.push(frames[0])
    full, push, diff = [], [], 0.0
    for f in frames:
        t_full, p_full = timed(pred.predict, instruction, before, f)
        t_push, p_push = timed(stream.push, f)
        full.append(t_full)
        push.append(t_push)
        diff = max(diff, abs(p_full - p_push))
    ratio = median(push) / median(full)
    rows = [("frames timed (each path)", n),
            ("stream setup: before image + instruction (ms)", setup_s * 1e3),
            ("full pair predict: p50 (ms)", median(full) * 1e3),
            ("full pair predict: p95 (ms)", percentile(full, 95) * 1e3),
            ("stream push, per frame: p50 (ms)", median(push) * 1e3),
            ("stream push, per frame: p95 (ms)", percentile(push, 95) * 1e3),
            ("max |push - predict| over the frames", f"{diff:.1e}"),
            ("noise: full pair p95 / p50", percentile(full, 95) / median(full)),
            ("per-frame cost / full pair predict", ratio)]
    data = {"frames": n, "setup_s": setup_s, "full_s": full, "push_s": push, "max_abs_diff": diff,
            "full_p50_ms": median(full) * 1e3, "push_p50_ms": median(push) * 1e3, "ratio": ratio,
            "device": pred.device, "fast_path": stream.fast}
    report("stream", rows, data, started, quick)
    print(f"per-frame {median(push) * 1e3:.1f} ms, full pair {median(full) * 1e3:.1f} ms")
    print(f"per-frame cost / full pair predict = {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
