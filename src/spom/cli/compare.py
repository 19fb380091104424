"""`spom compare`: two sets of checkpoints (e.g. one recipe's seeds against another's), paired
seed by seed, on one or more splits: accuracy and instruction-swap accuracy as mean ± std over
the seeds, the exact McNemar test on the pooled (seed, episode) pairs, the bootstrap CI of the
difference, and Welch's test over the seeds (spom.bench.stats: the first two hold the models
fixed, the last asks whether the recipes differ). An ablation's with / without, on the held-out
splits too."""

from __future__ import annotations

from spom.cli.common import (cache_dir, checkpoint_inputs, dataset_args, features_in_arg, output_file, read_data,
                             refuse_overwriting_inputs, runtime_args, split_csv)
from spom.errors import SpomError


def register(sub) -> None:
    c = sub.add_parser("compare", help="two sets of checkpoints, paired seed by seed, on one or more splits")
    c.add_argument("--a", nargs="+", required=True, metavar="CHECKPOINT", help="the first set (one per seed)")
    c.add_argument("--b", nargs="+", required=True, metavar="CHECKPOINT",
                   help="the second set, in the same seed order")
    dataset_args(c)
    c.add_argument("--splits", default="test", help="comma-separated splits, e.g. test,test-camera,test-task "
                                                    "(default: %(default)s)")
    c.add_argument("--report", required=True, help="JSON report path")
    features_in_arg(c)
    runtime_args(c)
    c.set_defaults(func=run)


def run(a) -> None:
    import numpy as np

    from spom.atomic import atomic_write_json
    from spom.bench.stats import paired
    from spom.features.cache import FeatureCache
    from spom.metrics import format_mean_std, format_paired, mean_std
    from spom.predict import Predictor

    if len(a.a) != len(a.b):
        raise SpomError(f"--a has {len(a.a)} checkpoints and --b {len(a.b)}: they are paired seed by seed")
    path = output_file("--report", a.report)
    refuse_overwriting_inputs({"--report": [path]}, [a.data, *(c for ck in a.a + a.b for c in checkpoint_inputs(ck))])
    ds = read_data(a)
    splits = split_csv(a.splits) or ["test"]
    episodes = {}
    for s in splits:
        episodes[s] = ds.split(s)
        if not episodes[s]:
            raise SpomError(f"{a.data}: split '{s}' holds no valid episodes")
        if any(e.label is None for e in episodes[s]):
            raise SpomError(f"{a.data}: split '{s}' has unlabelled episodes ('succeeded' is null)")
    cache = FeatureCache(cache_dir(a))
    correct = {side: {s: [] for s in splits} for side in ("a", "b")}
    for side, checkpoints in (("a", a.a), ("b", a.b)):
        for ck in checkpoints:
            pred = Predictor.load(ck, a.device, a.precision)
            for s in splits:
                probs = pred.probs(pred.episode_table(episodes[s], cache, features_in=a.features_in))
                correct[side][s].append((probs >= pred.threshold) == np.array([e.label for e in episodes[s]]))
    report = {"a": a.a, "b": a.b, "data": str(a.data), "splits": {}}
    for s in splits:
        swap = np.array([e.failure_mode == "instruction_swap" for e in episodes[s]])
        entry = {"n": len(episodes[s])}
        for side in ("a", "b"):
            rows = correct[side][s]
            entry[side] = {"accuracy": mean_std([float(r.mean()) for r in rows]),
                           **({"swap_accuracy": mean_std([float(r[swap].mean()) for r in rows])} if swap.any() else {})}
        entry.update(paired(np.stack(correct["a"][s]), np.stack(correct["b"][s])))
        report["splits"][s] = entry
        m, welch = entry["mcnemar"], entry["seeds"]["welch_p_value"]
        swaps = (f" (swaps {format_mean_std(entry['a']['swap_accuracy'])} vs {format_mean_std(entry['b']['swap_accuracy'])})"
                 if swap.any() else "")
        print(f"{s}, {entry['n']} episodes: a {format_mean_std(entry['a']['accuracy'])} vs b "
              f"{format_mean_std(entry['b']['accuracy'])}{swaps}; {m['only_a_correct']} right only for a, "
              f"{m['only_b_correct']} only for b ({format_paired(m['p_value'], welch)})")
    atomic_write_json(path, report)
    print(f"wrote {path}")
