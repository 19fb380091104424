"""Robot-data readers: episodes per second and peak memory for RLDS (RT-1) and LeRobot v2.1 / v3.0.

Synthetic data of realistic size: 256x320 photo-like JPEG frames (RLDS) or H.264 video (LeRobot),
a few hundred steps per episode. For each reader: the metadata scan (what a build reads of every
source episode), first+last frame reads, 16-frame reads, and a whole SP-RT-1 build. Peak memory
of each step, run again in a fresh process: growth of its peak RSS (which counts what pyarrow and
FFmpeg allocate) and the tracemalloc peak (Python objects only), beside the size of one episode
and of the largest source file (bounded memory: the first, not the second).

    python benchmarks/bench_readers.py [--quick]
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from _common import ROOT, median, parse_args, photo_like, report

sys.path.insert(0, str(ROOT / "tests"))  # the writers of the real formats live with the tests
from formats import write_lerobot, write_rlds  # noqa: E402


def _episodes(n: int, steps: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    base = [photo_like(rng, 320)[:256] for _ in range(8)]  # a few scenes, shifted per step
    eps = []
    for i in range(n):
        frames = [np.roll(base[(i + k // 50) % 8], k, axis=1) for k in range(steps)]
        eps.append({"instruction": ["pick coke can", "open top drawer", "place apple in bowl"][i % 3],
                    "frames": frames, "rewards": [0] * (steps - 1) + [int(i % 3 != 2)]})
    return eps


def _rss_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _sources(tmp: Path) -> dict:
    from spom.data.lerobot import LeRobotSource
    from spom.data.rlds import RLDSSource

    return {"rlds": lambda: RLDSSource(tmp / "rlds"),
            "lerobot-v2.1": lambda: LeRobotSource(tmp / "v21", "observation.images.image"),
            "lerobot-v3.0": lambda: LeRobotSource(tmp / "v30", "observation.images.image")}


def _steps(make, tmp: Path, name: str, scanned: bool = True) -> dict:
    """The measured steps; the frame reads need the episodes scanned first (not measured)."""
    from spom.data.recipe import RecipeConfig, build, picks_for

    src = make()
    index = list(src.scan()) if scanned else []
    k = [0]

    def build_once():
        k[0] += 1
        build(make(), tmp / f"out-{name}-{k[0]}-{time.monotonic_ns()}", RecipeConfig(), "bench",
              progress=False)

    return {"scan": lambda: list(make().scan()),
            "first+last": lambda: [src.frames(e, picks_for(e.steps, 0)) for e in index],
            "16 frames": lambda: [src.frames(e, picks_for(e.steps, 16)[2:]) for e in index],
            "build": build_once}


def _child(name: str, step: str, tmp: str) -> None:
    """Run one step in this fresh process; print its peak RSS growth and Python peak (MB)."""
    fn = _steps(_sources(Path(tmp))[name], Path(tmp), name, scanned=step.startswith(("first", "16")))[step]
    Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS: the peak from here on
    before = _rss_mb("VmRSS")
    tracemalloc.start()
    fn()
    python_peak = tracemalloc.get_traced_memory()[1] / 2**20
    print(json.dumps({"rss_growth_mb": _rss_mb("VmHWM") - before, "python_peak_mb": python_peak}))


def _memory(name: str, step: str, tmp: Path) -> dict:
    r = subprocess.run([sys.executable, __file__, "--child", name, step, str(tmp)],
                       capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    args = parse_args(__doc__.splitlines()[0])
    n, steps, repeats = (3, 30, 1) if args.quick else (12, 200, 3)
    started = time.perf_counter()

    eps = _episodes(n, steps)
    rows, data = [], {"episodes": n, "steps_per_episode": steps, "frame": [256, 320], "readers": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        write_rlds(tmp / "rlds", eps, shards=2)
        write_lerobot(tmp / "v21", eps, version="v2.1")
        write_lerobot(tmp / "v30", eps, version="v3.0")
        print(f"wrote synthetic datasets in {time.perf_counter() - t:.0f} s")
        for name, make in _sources(tmp).items():
            files = [p for p in Path(make().root).rglob("*") if p.is_file()]
            largest = max(p.stat().st_size for p in files) / 2**20
            total = sum(p.stat().st_size for p in files) / 2**20
            result = {"source_mb": round(total, 1), "largest_file_mb": round(largest, 1),
                      "episode_mb": round(total / n, 1)}
            for step, fn in _steps(make, tmp, name).items():
                times = []
                for _ in range(repeats):
                    t = time.perf_counter()
                    fn()
                    times.append(time.perf_counter() - t)
                mem = _memory(name, step, tmp)
                result[step] = {"episodes_per_s": round(n / median(times), 2),
                                **{k: round(v, 1) for k, v in mem.items()}}
                rows.append((f"{name} {step}: episodes/s", n / median(times)))
                rows.append((f"{name} {step}: peak RSS growth / Python peak MB",
                             f"{mem['rss_growth_mb']:.1f} / {mem['python_peak_mb']:.1f}"))
            rows.append((f"{name}: one episode / largest file MB", f"{total / n:.1f} / {largest:.1f}"))
            data["readers"][name] = result
    report("readers", rows, data, started, args.quick)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        _child(*sys.argv[2:5])
    else:
        main()
