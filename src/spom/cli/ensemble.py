"""`spom ensemble`: checkpoints of one recipe trained apart (one seed a cluster job, or a run made
before spom wrote RUN/ensemble) as one seed ensemble, recalibrated and measured on a dataset's
splits as `spom train` measures the one it writes (spom.model.ensemble)."""

from __future__ import annotations

from spom.cli.common import (cache_dir, checkpoint_inputs, dataset_args, features_in_arg, read_data,
                             refuse_overwriting_inputs, runtime_args)
from spom.errors import SpomError


def register(sub) -> None:
    e = sub.add_parser("ensemble", help="checkpoints of one recipe (its seeds) as one model, calibrated on a dataset")
    e.add_argument("--checkpoints", nargs="+", required=True, metavar="CHECKPOINT",
                   help="two or more checkpoints of one recipe (same preset, backbones and token layout)")
    dataset_args(e)
    e.add_argument("--out", required=True, help="the ensemble's checkpoint folder")
    features_in_arg(e)
    runtime_args(e)
    e.set_defaults(func=run)


def run(a) -> None:
    from spom.data.layout import OOD_SPLITS, fingerprint
    from spom.experiment import Assessor, held_out_splits, load_tables, seed_ensemble
    from spom.model import SeedEnsemble
    from spom.predict import Predictor

    if len(a.checkpoints) < 2:
        raise SpomError("--checkpoints: an ensemble needs at least two")
    refuse_overwriting_inputs({"--out": [a.out]}, [a.data, *(c for ck in a.checkpoints for c in checkpoint_inputs(ck))])
    members = [Predictor.load(ck, a.device, a.precision) for ck in a.checkpoints]  # each one's backbones checked
    for ck, m in zip(a.checkpoints, members):
        if isinstance(m.model, SeedEnsemble):
            raise SpomError(f"{ck}: is a seed ensemble already; give the checkpoints of its seeds")
    first = members[0]
    for ck, m in zip(a.checkpoints[1:], members[1:]):
        if m.config["preset"]["representation"] != first.config["preset"]["representation"] \
                or m.config.get("backbones") != first.config.get("backbones"):
            raise SpomError(f"{ck}: its representation or backbones differ from {a.checkpoints[0]}'s: "
                            "an ensemble's members read the same features")
    ds = read_data(a)
    if not ds.split("valid") or any(e.label is None for e in ds.split("valid")):
        raise SpomError(f"{a.data}: needs a labelled 'valid' split (the ensemble is calibrated on it)")
    splits = ("valid", "test") + OOD_SPLITS
    tables, pool, cache = load_tables(ds, first.preset, cache_dir(a), splits, pool=first.pool,
                                      features_in=a.features_in)
    assess = Assessor(tables, ds, pool, cache, a.precision, first.preset, held_out_splits(ds))
    seeds = [m.config["preset"]["train"].get("seed") for m in members]
    about = {"members_from": [str(ck) for ck in a.checkpoints],
             "calibrated_on": {"root": str(ds.root), "fingerprint": fingerprint(ds)}}
    entry = seed_ensemble([m.model for m in members], [m.temperature for m in members], seeds, a.out,
                          first.config["preset"], {"backbones": pool.ids(), "dataset": first.config.get("dataset")},
                          assess, about)
    line = f"ensemble of {len(members)} (seeds {seeds}): {entry['checkpoint']}, validation accuracy " \
           f"{100 * entry['valid_accuracy']:.2f}"
    if "test_accuracy" in entry:
        line += f", test accuracy {100 * entry['test_accuracy']:.2f}"
    print(line)
    for split, h in entry.get("held_out", {}).items():
        print(f"  {split}: accuracy {100 * h['accuracy']:.2f}" + (f", AUROC {h['auroc']:.4f}" if h.get("auroc") is not None else ""))
