"""`spom eval`: a checkpoint on a dataset split, the report JSON with PNGs beside it."""

from __future__ import annotations

import json

from spom.cli.common import cache_dir, dataset_args, runtime_args, read_data
from spom.errors import SpomError


def register(sub) -> None:
    ev = sub.add_parser("eval", help="evaluate a checkpoint on a dataset split")
    ev.add_argument("--checkpoint", required=True)
    dataset_args(ev)
    ev.add_argument("--split", default="test")
    ev.add_argument("--report", required=True, help="JSON report path (PNGs are written next to it)")
    ev.add_argument("--no-labels", action="store_true", help="only predict; write p_success per episode")
    runtime_args(ev)
    ev.set_defaults(func=run)


def run(a) -> None:
    from spom.evaluate import episode_report, save_predictions, save_report
    from spom.features.cache import FeatureCache
    from spom.predict import Predictor

    pred = Predictor.load(a.checkpoint, a.device, a.precision)
    ds = read_data(a)
    episodes = ds.split(a.split)
    if not episodes:
        raise SpomError(f"{a.data}: split '{a.split}' holds no valid episodes")
    unlabelled = [e.id for e in episodes if e.label is None]
    if unlabelled and not a.no_labels:
        raise SpomError(f"{a.data}: episode {unlabelled[0]} has no label ('succeeded' is null); "
                        "use --no-labels to only predict")
    probs = pred.predict_episodes(episodes, FeatureCache(cache_dir(a)))
    extra = {"representations": pred.representations, "checkpoint": str(a.checkpoint),
             "data": str(a.data), "split": a.split, "device": pred.device}
    if a.no_labels:
        save_predictions(a.report, episodes, probs, pred.threshold, extra)
        print(f"wrote predictions for {len(episodes)} episodes to {a.report}")
        return
    report = episode_report(episodes, probs, pred.threshold, extra)
    files = save_report(report, a.report, episodes, probs)
    print(f"accuracy {report['accuracy']:.4f} (95% CI {report['accuracy_ci95'][0]:.4f}-"
          f"{report['accuracy_ci95'][1]:.4f}), auroc {report['auroc']}, ece {report['ece']:.4f}, n {report['n']}")
    print(f"representations used: {json.dumps(pred.representations)}; device: {pred.device}")
    print("wrote " + ", ".join(str(f) for f in files))
