"""SP-MW build cost: render time per frame with default vs tuned scene settings, and the
episodes per second of a small build.

    python benchmarks/bench_metaworld.py [--episodes 40] [--workers 2] [--size 224]
"""

import argparse
import os
import statistics
import tempfile
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")


def render_ms(fast: bool, size: int, frames: int = 30) -> float:
    from spom.data.metaworld import Actor, TaskEnv

    env = TaskEnv("drawer-open", size, fast=fast)
    run = env.rollout(0, Actor(env.policy))
    env.render(run.states[0])  # the first frame also creates the GL context
    times = []
    for i in range(frames):
        t = time.perf_counter()
        env.render(run.states[i % len(run.states)])
        times.append(time.perf_counter() - t)
    env.close()
    return 1000 * statistics.median(times)


def main() -> None:
    from spom.data.metaworld import build_metaworld

    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--size", type=int, default=224)
    args = ap.parse_args()

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        default, tuned = render_ms(False, args.size), render_ms(True, args.size)
    print(f"render {args.size}x{args.size} corner: default {default:.1f} ms/frame, "
          f"tuned {tuned:.1f} ms/frame ({default / tuned:.1f}x)")

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        build_metaworld(os.path.join(tmp, "SP-MW"), episodes=args.episodes, size=args.size,
                        workers=args.workers, progress=False)
        seconds = time.perf_counter() - t
    print(f"build {args.episodes} episodes, {args.workers} workers: {seconds:.1f} s "
          f"({args.episodes / seconds:.2f} episodes/s)")


if __name__ == "__main__":
    main()
