"""`spom label` throughput: one process vs Ray Data (a local Ray of 2 CPUs), on this machine.

A synthetic dataset of 300 episodes (224×224 photo-like JPEGs, the test split) and an
offline-preset checkpoint (1 epoch on 48 other episodes). Every run is the command itself, in a
fresh process, from an empty feature cache (features computed, then the model), so a run costs
what labelling new fleet logs costs:

    single   spom label                          (one process, torch threads as spom picks them)
    ray      spom label --ray --ray-cpus 2       (a local Ray: 2 actors, 1 torch thread each)

Each on the first 100 episodes (--shard 0/3) and on all 300, twice, interleaved (the machine is
shared: medians). The marginal rate (200 episodes over the time difference) is the steady-state
episodes/s, and the 100-episode time less 100 episodes at that rate the fixed cost (imports,
checkpoint, Ray's start, actors); the projected time for 1M episodes is the fixed cost (0 where
noise makes it negative) + 1M / rate. Also single at --threads 1 on 100 episodes, whose file must
be Ray's byte for byte (the thread count an actor has).

    python benchmarks/bench_label.py [--quick]
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import ROOT, median, parse_args, report, synthetic_dataset

MILLION = 1_000_000


def label(tmp: Path, name: str, data: Path, run_dir: Path, extra: list[str]) -> tuple[float, str]:
    """(process wall seconds, stdout) of one `spom label` from an empty cache."""
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    env.pop("SPOM_THREADS", None)  # the flags say the threads
    cmd = [sys.executable, "-m", "spom.cli", "label", "--checkpoint", str(run_dir), "--data", str(data),
           "--cache", str(tmp / f"cache-{name}"), "--out", str(tmp / f"{name}.jsonl"), "--device", "cpu", *extra]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    return wall, done.stdout


def main():
    args = parse_args(__doc__.splitlines()[0])
    started = time.perf_counter()
    n = 24 if args.quick else 300
    with tempfile.TemporaryDirectory(prefix="spom-bench-label-") as tmp:
        run(Path(tmp), n, args.quick, started)


def run(tmp: Path, n: int, quick: bool, started: float):
    from spom.data.layout import read_dataset
    from spom.experiment import train_run
    from spom.presets import get_preset

    data = synthetic_dataset(tmp / "data", {"test": n})
    train = synthetic_dataset(tmp / "train-data", {"train": 32, "valid": 16}, seed=1)
    p = get_preset("offline")
    train_run(read_dataset(train), tmp / "run", dataclasses.replace(p, train=dataclasses.replace(p.train, epochs=1)),
              cache_dir=tmp / "train-cache", progress=False)
    small = n // 3
    modes = {"single": [], "ray": ["--ray", "--ray-cpus", "2"]}
    times: dict[tuple, list] = {}
    for rep in range(1 if quick else 2):
        for size, shard in ((small, ["--shard", "0/3"]), (n, [])):
            for mode, flags in modes.items():
                wall, _ = label(tmp, f"{mode}-{size}-{rep}", data, tmp / "run", flags + shard)
                times.setdefault((mode, size), []).append(wall)
    walls = {k: median(v) for k, v in times.items()}
    walls["single-1", small], _ = label(tmp, f"single-1-{small}", data, tmp / "run",
                                        ["--threads", "1", "--shard", "0/3"])
    same = (tmp / f"single-1-{small}.jsonl").read_bytes() == (tmp / f"ray-{small}-0.jsonl").read_bytes()

    rows, figures = [("episodes (224×224 JPEG pairs)", f"{small} and {n}")], {}
    for mode in modes:
        rate = (n - small) / (walls[mode, n] - walls[mode, small])
        fixed = walls[mode, small] - small / rate
        projected_h = (max(fixed, 0.0) + MILLION / rate) / 3600
        figures[mode] = {"wall_s": {str(small): walls[mode, small], str(n): walls[mode, n]},
                         "episodes_per_s": rate, "fixed_s": fixed, "projected_1M_hours": projected_h}
        rows += [(f"{mode}: wall, {small} / {n} episodes (s)", f"{walls[mode, small]:.1f} / {walls[mode, n]:.1f}"),
                 (f"{mode}: episodes/s, whole run of {n}", n / walls[mode, n]),
                 (f"{mode}: episodes/s (marginal)", rate), (f"{mode}: fixed cost (s)", fixed),
                 (f"{mode}: projected 1M episodes (h)", projected_h)]
    rows += [("ray / single episodes/s", figures["ray"]["episodes_per_s"] / figures["single"]["episodes_per_s"]),
             (f"single --threads 1, {small} episodes: wall (s)", walls["single-1", small]),
             ("  its file = Ray's, byte for byte", same)]
    report("label", rows, {"episodes": n, "small": small, "modes": figures, "same_bytes_at_1_thread": same,
                           "walls": {f"{m}-{s}": w for (m, s), w in walls.items()},
                           "runs": {f"{m}-{s}": t for (m, s), t in times.items()}}, started, quick)


if __name__ == "__main__":
    main()
