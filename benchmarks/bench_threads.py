"""One training epoch (offline preset, features cached) quiet and next to a competing process,
with torch's default threads, 1 thread, 2 threads and spom's auto default (spom.threads).

    quiet       nothing else started by this script (the machine may have its own load: see
                the load average in the footer)
    load        a child process doing small torch matmuls (256×256) in a loop on its default
                threads, as another torch program on a robot's computer would; started after
                the quiet rounds, stopped at the end

    default     torch's own default: one thread per core of the machine
    auto        spom.threads.set_threads(None), decided while the condition runs (under load,
                after the child has started)

Rounds interleave the thread settings (settings naming the same count share one timing);
figures are medians; ratios are to the quiet epoch, the fastest quiet setting (torch's default
on an idle machine). The last line is the auto default's epoch under load over that.

    python benchmarks/bench_threads.py [--quick]
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import median, parse_args, report, synthetic_dataset, timed

from spom.data.layout import read_dataset
from spom.experiment import resolve_representation
from spom.features.cache import FeatureCache
from spom.presets import get_preset
from spom.representation.assemble import episode_features
from spom.representation.pool import BackbonePool
from spom.threads import free_cores, set_threads
from spom.train import fit

COMPETITOR = """
import sys, torch
a, b = torch.randn(256, 256), torch.randn(256, 256)
print("ready", torch.get_num_threads(), flush=True)
while True:
    a @ b
"""


class Competitor:
    """A child process running small matmuls on torch's default threads until stopped."""

    def __enter__(self):
        env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
        self.proc = subprocess.Popen([sys.executable, "-c", COMPETITOR], stdout=subprocess.PIPE,
                                     text=True, env=env)
        line = self.proc.stdout.readline().split()
        if not line or line[0] != "ready":
            raise RuntimeError("the competing process did not start")
        self.threads = int(line[1])
        time.sleep(1.0)  # let it reach its steady state before anything is measured
        return self

    def __exit__(self, *exc):
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def main():
    args = parse_args(__doc__.splitlines()[0])
    started = time.perf_counter()
    import torch

    default_threads = torch.get_num_threads()  # before anything sets it
    counts, rounds = ({"train": 12, "valid": 4}, 1) if args.quick else ({"train": 200, "valid": 50}, 2)
    with tempfile.TemporaryDirectory(prefix="spom-bench-threads-") as tmp:
        ds = read_dataset(synthetic_dataset(Path(tmp) / "data", counts))
        preset = resolve_representation(get_preset("offline"), ds)
        train_cfg = dataclasses.replace(preset.train, epochs=1)
        encoders = BackbonePool(preset.representation)
        cache = FeatureCache(Path(tmp) / "cache")
        train_eps, tasks = ds.split("train"), [e.task for e in ds.split("train")]
        train = episode_features(encoders, train_eps, cache, False)
        valid = episode_features(encoders, ds.split("valid"), cache, False)

        def epoch():
            fit(preset.decoder, train_cfg, train, valid, tasks, progress=False)

        def run() -> dict:
            auto = free_cores()
            settings = {"default": default_threads, "1": 1, "2": 2, "auto": auto}
            set_threads(1)
            epoch()  # warm-up (1 thread: cheap whatever the load)
            # Settings that name the same count (on 2 cores, default = 2) share their timings.
            by_count = {n: [] for n in dict.fromkeys(settings.values())}
            for _ in range(rounds):
                for n, t in by_count.items():
                    set_threads(n)
                    t.append(timed(epoch)[0])
            times = {k: by_count[n] for k, n in settings.items()}
            return {"threads": settings, "epoch_s": times,
                    "epoch_median_s": {k: median(t) for k, t in times.items()}}

        quiet = run()
        with Competitor() as child:
            loaded = run()
        set_threads(default_threads)

    # The quiet epoch: the fastest quiet setting (torch's default on an idle machine; fewer
    # threads where the machine already has a load of its own).
    base = min(quiet["epoch_median_s"].values())
    rows = [("train / valid episodes", f"{counts['train']} / {counts['valid']}"), ("rounds", rounds),
            ("competing process: torch threads", child.threads)]
    for name, res in (("quiet", quiet), ("load", loaded)):
        for k, n in res["threads"].items():
            rows.append((f"{name}, {k} threads ({n}): epoch (s)", res["epoch_median_s"][k]))
        for k, n in res["threads"].items():
            rows.append((f"{name}, {k} threads ({n}) / quiet epoch", res["epoch_median_s"][k] / base))
    rows.append(("quiet epoch (fastest quiet setting) (s)", base))
    rows.append(("noise: quiet default epoch max / min",
                 max(quiet["epoch_s"]["default"]) / min(quiet["epoch_s"]["default"])))
    ratio = loaded["epoch_median_s"]["auto"] / base
    data = {"preset": "offline", "train_episodes": counts["train"], "valid_episodes": counts["valid"],
            "rounds": rounds, "torch_default_threads": default_threads,
            "competitor_threads": child.threads, "quiet": quiet, "load": loaded,
            "quiet_epoch_s": base, "load_auto_over_quiet": ratio}
    report("threads", rows, data, started, args.quick)
    print(f"competing load: auto threads epoch / quiet epoch = {ratio:.1f}×")


if __name__ == "__main__":
    main()
