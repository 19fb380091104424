"""One training epoch from cached features vs one that recomputes the features, offline preset.

    cached      fit(epochs=1) on a FeatureTable built beforehand (what spom does)
    recompute   episode_features(train split, no cache) — encode every image and instruction —
                then the same fit(epochs=1)

Both include fit's per-epoch validation pass and best-model copy; the validation table is
shared (built once), so the recompute side is if anything flattered. Rounds interleave the
two; figures are medians, the ratio is the median of per-round ratios.

    python benchmarks/bench_training.py [--quick]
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
from spom.features.table import Encoders, episode_features
from spom.model.config import offline_preset
from spom.train import fit


def main():
    args = parse_args(__doc__.splitlines()[0])
    started = time.perf_counter()
    counts, rounds = ({"train": 12, "valid": 4}, 1) if args.quick else ({"train": 200, "valid": 50}, 3)
    with tempfile.TemporaryDirectory(prefix="spom-bench-training-") as tmp:
        ds = read_dataset(synthetic_dataset(Path(tmp) / "data", counts))
        preset = resolve_representation(offline_preset(), ds)  # no narratives here: SR + language
        train_cfg = dataclasses.replace(preset.train, epochs=1)
        encoders = Encoders(preset.representation)
        encoders.ids()  # load the backbones outside the timings
        train_eps, tasks = ds.split("train"), [e.task for e in ds.split("train")]
        cache = FeatureCache(Path(tmp) / "cache")
        build_s, train = timed(episode_features, encoders, train_eps, cache, False)
        valid = episode_features(encoders, ds.split("valid"), cache, False)

        def cached_epoch():
            fit(preset.decoder, train_cfg, train, valid, tasks, progress=False)

        def recompute_epoch():
            table = episode_features(encoders, train_eps, None, False)
            fit(preset.decoder, train_cfg, table, valid, tasks, progress=False)

        cached_epoch()  # warm-up
        t_cached, t_recompute, ratios = [], [], []
        for _ in range(rounds):
            t_cached.append(timed(cached_epoch)[0])
            t_recompute.append(timed(recompute_epoch)[0])
            ratios.append(t_recompute[-1] / t_cached[-1])

    n = counts["train"]
    rows = [("train / valid episodes", f"{n} / {counts['valid']}"), ("rounds", rounds),
            ("first feature build, cold cache (s)", build_s),
            ("epoch from cache (s)", median(t_cached)),
            ("epoch recomputing features (s)", median(t_recompute)),
            ("recompute / cached (median ratio)", median(ratios)),
            ("cached epoch (samples/s)", n / median(t_cached)),
            ("noise: cached epoch max / min", max(t_cached) / min(t_cached)),
            ("30-epoch preset: cached (min)", 30 * median(t_cached) / 60),
            ("30-epoch preset: recompute (min)", 30 * median(t_recompute) / 60)]
    data = {"preset": "offline", "representation": preset.representation.to_dict(),
            "train_episodes": n, "valid_episodes": counts["valid"], "rounds": rounds,
            "feature_build_cold_s": build_s, "epoch_cached_s": t_cached,
            "epoch_recompute_s": t_recompute, "recompute_over_cached": ratios,
            "epoch_cached_median_s": median(t_cached), "epoch_recompute_median_s": median(t_recompute),
            "recompute_over_cached_median": median(ratios)}
    report("training", rows, data, started, args.quick)


if __name__ == "__main__":
    main()
