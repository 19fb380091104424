"""A run's models trained one after another vs side by side (`--parallel-seeds`, what the demo
does on CPUs), offline preset, features cached: the demo's three variants × 3 seeds.

    one thread          one model's epochs at 1 torch thread
    torch's threads     the same at torch's default (one per core)
    sequential          the 9 models one after another at torch's default threads
    side by side        the 9 models queued on one worker process per thread (one thread each)

Rounds interleave the settings; figures are medians of wall seconds.

    python benchmarks/bench_seeds.py [--quick]
"""

from __future__ import annotations

import dataclasses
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
from spom.seeds import Job, trained
from spom.threads import set_threads
from spom.train import fit

VARIANTS = ("contrastive", "after_only", "instruction_only")


def main():
    args = parse_args(__doc__.splitlines()[0])
    started = time.perf_counter()
    import torch

    threads = torch.get_num_threads()
    counts, epochs, rounds = ({"train": 12, "valid": 4}, 1, 1) if args.quick else ({"train": 300, "valid": 60}, 3, 2)
    with tempfile.TemporaryDirectory(prefix="spom-bench-seeds-") as tmp:
        ds = read_dataset(synthetic_dataset(Path(tmp) / "data", counts))
        preset = resolve_representation(get_preset("offline"), ds)
        cfg = dataclasses.replace(preset.train, epochs=epochs)
        encoders = BackbonePool(preset.representation)
        cache = FeatureCache(Path(tmp) / "cache")
        tasks = [e.task for e in ds.split("train")]
        train = episode_features(encoders, ds.split("train"), cache, False)
        valid = episode_features(encoders, ds.split("valid"), cache, False)
        jobs = [Job(dataclasses.replace(preset.decoder, variant=v), seed, v, train, tasks)
                for v in VARIANTS for seed in (0, 1, 2)]

        def one_model(n):
            set_threads(n)
            fit(preset.decoder, cfg, train, valid, tasks, progress=False)

        def all_models(parallel):
            set_threads(threads)
            for _ in trained(jobs, cfg, valid, parallel=parallel, device=torch.device("cpu"),
                             progress=False):
                pass

        one_model(1)  # warm-up
        times = {"one thread": [], "torch's threads": [], "sequential": [], "side by side": []}
        for _ in range(rounds):
            times["one thread"].append(timed(one_model, 1)[0])
            times["torch's threads"].append(timed(one_model, threads)[0])
            times["sequential"].append(timed(all_models, False)[0])
            times["side by side"].append(timed(all_models, True)[0])
        set_threads(threads)

    med = {k: median(v) for k, v in times.items()}
    rows = [("train / valid episodes", f"{counts['train']} / {counts['valid']}"),
            ("epochs a model", epochs), ("rounds", rounds), ("torch threads", threads),
            ("one λ-Repformer, 1 thread (s)", med["one thread"]),
            (f"one λ-Repformer, {threads} threads (s)", med["torch's threads"]),
            (f"{len(jobs)} models one after another (s)", med["sequential"]),
            (f"{len(jobs)} models side by side (s)", med["side by side"]),
            ("sequential / side by side", med["sequential"] / med["side by side"])]
    data = {"preset": "offline", "counts": counts, "epochs": epochs, "rounds": rounds, "threads": threads,
            "variants": list(VARIANTS), "seconds": times, "median_s": med,
            "speedup": med["sequential"] / med["side by side"]}
    report("seeds", rows, data, started, args.quick)


if __name__ == "__main__":
    main()
