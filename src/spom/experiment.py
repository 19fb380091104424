"""A training run: features for every split computed once (through the cache), then one model
per (variant, seed), each selected on validation and evaluated on test; mean ± std over seeds."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from spom.atomic import atomic_write_json
from spom.checkpoint import copy_checkpoint, save_checkpoint
from spom.data.layout import Dataset, fingerprint
from spom.errors import SpomError
from spom.evaluate import episode_report, save_report, swap_accuracy
from spom.features.cache import FeatureCache
from spom.features.table import Encoders, episode_features
from spom.metrics import mcnemar, mean_std
from spom.model.config import Preset
from spom.finetune import check_unfreeze, cost_warning, representations
from spom.train import fit, predict_logits, probs_from_logits

THRESHOLD = 0.5
VARIANT_NAMES = {"contrastive": "λ-Repformer", "after_only": "instruction+after",
                 "instruction_only": "instruction only"}


def resolve_representation(preset: Preset, ds: Dataset) -> Preset:
    """NR needs narrative text: a configured narrator, or a dataset whose every episode has both
    narrative fields (null ones are recorded narrator failures). Otherwise SR/AR alone (and says so)."""
    rep = preset.representation
    if rep.nr and not rep.narrator and not all("narrative_before" in e.extra and "narrative_after" in e.extra
                                               for e in ds.all_episodes()):
        rep = rep.without_nr()
    return dataclasses.replace(preset, representation=rep)


def load_tables(ds: Dataset, preset: Preset, cache_dir, splits=("train", "valid", "test"), progress=True,
                encoders: Encoders | None = None):
    encoders = encoders or Encoders(preset.representation, preset.train.unfreeze)
    cache = FeatureCache(cache_dir)
    tables = {s: episode_features(encoders, ds.split(s), cache, progress) for s in splits if s in ds.splits}
    return tables, encoders, cache


def train_run(ds: Dataset, out, preset: Preset, seeds=(0,), variants=("contrastive",), cache_dir=None,
              progress: bool = True, log=print) -> dict:
    out = Path(out)
    for required in ("train", "valid"):  # say so before any work
        unlabelled = [e.id for e in ds.split(required) if e.label is None]
        if unlabelled:
            raise SpomError(f"{ds.root}: {required} episode {unlabelled[0]} has no label "
                            "('succeeded' is null); unlabelled data serves predict and eval --no-labels")
    preset = resolve_representation(preset, ds)
    encoders = Encoders(preset.representation, preset.train.unfreeze)
    if preset.train.unfreeze:
        check_unfreeze(preset.representation, preset.train.unfreeze, encoders.get)
        log(cost_warning(preset.train.unfreeze, len(ds.split("train")), len(ds.split("valid")),
                         preset.train.epochs, len(seeds)))
    tables, encoders, cache = load_tables(ds, preset, cache_dir, progress=progress, encoders=encoders)
    log(f"features: {cache.stats['hits']} cache hits, {cache.stats['misses']} computed"
        + (f", {cache.stats['corrupt']} corrupt entries recomputed" if cache.stats["corrupt"] else ""))
    if preset.representation.nr:
        missing = sum(t.narratives_missing for t in tables.values())
        log(f"narratives: {missing} of {2 * sum(len(t) for t in tables.values())} images have none "
            "(narrative missing: zero NR features)")
    train_tasks = [e.task for e in ds.split("train")]
    test_eps = ds.splits.get("test")
    meta_base = {"backbones": encoders.ids(), "threshold": THRESHOLD,
                 "dataset": {"root": str(ds.root), "fingerprint": fingerprint(ds)}}
    summary = {"preset": preset.name, "representations": representations(preset),
               "seeds": list(seeds), "models": {}}
    test_probs = {}  # (variant, seed) → P(success) per test episode: reports and paired comparisons
    for variant in variants:
        decoder = dataclasses.replace(preset.decoder, variant=variant)
        vpreset = dataclasses.replace(preset, decoder=decoder)
        vdir = out if variant == "contrastive" else out / variant
        runs = []
        for seed in seeds:
            tcfg = dataclasses.replace(preset.train, seed=seed)
            model, hist = fit(decoder, tcfg, tables["train"], tables["valid"], train_tasks, progress,
                              desc=f"{VARIANT_NAMES[variant]} seed {seed}", encoders=encoders)
            run = {"seed": seed, "valid_accuracy": hist["best"]["valid_accuracy"],
                   "best_epoch": hist["best"]["epoch"], "temperature": hist["temperature"]}
            if test_eps:
                probs = probs_from_logits(predict_logits(model, tables["test"]), hist["temperature"])
                run["test"] = episode_report(test_eps, probs, THRESHOLD)
                test_probs[variant, seed] = probs
            ckpt = save_checkpoint(vdir / f"seed{seed}" / "checkpoint", model,
                                   dataclasses.replace(vpreset, train=tcfg),
                                   {**meta_base, "image_shapes": model.image_shapes, "text_shapes": model.text_shapes,
                                    "temperature": hist["temperature"], "history": hist["history"],
                                    "metrics": dict(run)})
            run["checkpoint"] = str(ckpt)
            runs.append(run)
        best = max(runs, key=lambda r: r["valid_accuracy"])  # selection never looks at test
        copy_checkpoint(best["checkpoint"], vdir / "checkpoint")
        entry = {"name": VARIANT_NAMES[variant], "selected_seed": best["seed"],
                 "valid_accuracy": mean_std([r["valid_accuracy"] for r in runs]),
                 "runs": [{k: v for k, v in r.items() if k != "test"} for r in runs]}
        if test_eps:
            entry["test_accuracy"] = mean_std([r["test"]["accuracy"] for r in runs])
            swaps = [swap_accuracy(r["test"]) for r in runs]
            if None not in swaps:
                entry["test_swap_accuracy"] = mean_std(swaps)
            entry["selected_test"] = best["test"]
            save_report(best["test"], vdir / "test_report.json", test_eps, test_probs[variant, best["seed"]])
        summary["models"][variant] = entry
    if test_eps and "contrastive" in variants:
        summary["comparisons"] = paired_comparisons(test_probs, [e.label for e in test_eps], variants, seeds)
    atomic_write_json(out / "train_report.json", summary)
    return summary


def paired_comparisons(test_probs: dict, labels, variants, seeds) -> dict:
    """The λ-Repformer against each other variant on the same test episodes, pooled over seeds
    (seed s against seed s): McNemar's discordant counts and exact p-value. A mean ± std gap
    between models can be chance; this says how likely."""
    labels = np.asarray(labels, dtype=bool)

    def pooled(variant):  # right or wrong on each test episode, seed after seed
        return np.concatenate([(test_probs[variant, s] >= THRESHOLD) == labels for s in seeds])

    return {v: {"a": VARIANT_NAMES["contrastive"], "b": VARIANT_NAMES[v], **mcnemar(pooled("contrastive"), pooled(v))}
            for v in variants if v != "contrastive"}
