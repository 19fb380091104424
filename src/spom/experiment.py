"""A training run: features for every split computed once (through the cache), then one model
per (variant, seed), each selected on validation and evaluated on test; mean ± std over seeds."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from spom.atomic import atomic_write_json, copy_dir, writing
from spom.data.layout import OOD_SPLITS, Dataset, fingerprint
from spom.device import describe, resolve_device
from spom.distributed import from_env, main_first
from spom.errors import SpomError
from spom.evaluate import episode_report, instruction_sensitivity, save_report, swap_accuracy
from spom.features.cache import FeatureCache
from spom.features.store import choose_store
from spom.metrics import mcnemar, mean_std, seed_test
from spom.model.ensemble import SeedEnsemble
from spom.operating import STANDARD, chosen_table, realised_table
from spom.presets import Preset
from spom.representation.assemble import episode_features, estimated_bytes
from spom.representation.pool import BackbonePool
from spom.runlog import EpochLog, log
from spom.seeds import Job, check_parallel, trained
from spom.train import fit_temperature, predict_logits, probs_from_logits

THRESHOLD = 0.5
VARIANT_NAMES = {"contrastive": "λ-Repformer", "after_only": "instruction+after",
                 "instruction_only": "instruction only", "single_stream": "UNITER-style single stream"}


def resolve_representation(preset: Preset, ds: Dataset) -> Preset:
    """NR needs narrative text: a configured narrator, or a dataset whose every episode has both
    narrative fields (null ones are recorded narrator failures). Otherwise SR/AR alone (and says so)."""
    rep = preset.representation
    if rep.nr and not rep.narrator and not all("narrative_before" in e.extra and "narrative_after" in e.extra
                                               for e in ds.all_episodes()):
        rep = rep.without_nr()
    return dataclasses.replace(preset, representation=rep)


def load_tables(ds: Dataset, preset: Preset, cache_dir, splits=("train", "valid", "test"), progress=True,
                pool: BackbonePool | None = None, features_in: str = "auto"):
    """Every split's FeatureTable, in memory or in the feature store under the cache (features_in:
    auto, memory or disk; spom.features.store)."""
    pool = pool or BackbonePool(preset.representation, preset.train.unfreeze)
    cache = FeatureCache(cache_dir)
    splits = [s for s in splits if s in ds.splits]
    store = choose_store(features_in, estimated_bytes(pool, sum(len(ds.split(s)) for s in splits)),
                         cache.root / "tables")
    tables = {s: episode_features(pool, ds.split(s), cache, progress, store) for s in splits}
    return tables, pool, cache


def cost_warning(names: list[str], n_train: int, n_valid: int, epochs: int, seeds: int) -> str:
    per_epoch = 2 * (n_train + n_valid)  # before + after, training and validation passes
    return (f"warning: fine-tuning {', '.join(names)} end to end, no feature cache: every epoch "
            f"re-encodes every image (~{per_epoch} images an epoch, {per_epoch * epochs * seeds} in all "
            f"over {epochs} epochs × {seeds} seed(s)); far slower than frozen training")


def train_run(ds: Dataset, out, preset: Preset, seeds=(0,), variants=None, cache_dir=None,
              progress: bool = True, device="cpu", precision: str = "fp32", log_to=(),
              features_in: str = "auto", parallel_seeds: bool = False, own_views=()) -> dict:
    """Train every (variant, seed) on `device` at `precision` (variants: the preset's own by
    default; the first is the run's model, at RUN/checkpoint, the others under RUN/<variant>/); log_to: extra epoch sinks
    ("tensorboard") besides RUN/metrics.jsonl; features_in: where the feature tables live
    (auto, memory, disk: load_tables); parallel_seeds: the models side by side (spom.seeds).
    With several seeds, the run's model's seeds are also saved as one model, RUN/ensemble
    (spom.model.ensemble), measured like each seed.
    own_views: the variants that train on each training rollout's own view only, not on a
    build's further views of it (episodes with `of_episode`: extra cameras, orbit views).
    Under torchrun, each model is trained by all the processes together (spom.distributed)."""
    out = Path(out)
    for required in ("train", "valid"):  # say so before any work
        unlabelled = [e.id for e in ds.split(required) if e.label is None]
        if unlabelled:
            raise SpomError(f"{ds.root}: {required} episode {unlabelled[0]} has no label "
                            "('succeeded' is null); unlabelled data serves predict and eval --no-labels")
    preset = resolve_representation(preset, ds)
    variants = tuple(variants or (preset.decoder.variant,))
    group = from_env(resolve_device(device))  # under torchrun: one of several processes
    if group is not None:
        device = group.device
    if parallel_seeds:  # said before any work
        check_parallel(preset.train, group)
    started = time.time()
    show = progress and (group is None or group.main)  # one progress display under torchrun
    pool = BackbonePool(preset.representation, preset.train.unfreeze, device=device, precision=precision)
    if preset.train.unfreeze:
        pool.check_fine_tunable()
        log.warning(cost_warning(preset.train.unfreeze, len(ds.split("train")), len(ds.split("valid")),
                         preset.train.epochs, len(seeds)))
    with main_first(group):
        tables, pool, cache = load_tables(ds, preset, cache_dir, ("train", "valid", "test") + OOD_SPLITS,
                                          progress=show, pool=pool, features_in=features_in)
        # the validation videos' frames too (choose_stream_confirm reads them for every model):
        # now, rather than beside the training of models running side by side
        if stream_frames(preset, ds.split("valid")) and not preset.train.unfreeze:  # fine-tuned: pixels, not cached
            from spom.video import frame_table

            for e in tqdm([e for e in ds.split("valid") if e.frames], desc="validation frames", unit="episode",
                          disable=None if show else True, leave=False):
                frame_table(pool, e, cache)
    t_features = time.time() - started
    ood = held_out_splits(ds)
    train_eps = ds.split("train")
    training = dict.fromkeys(variants, (tables["train"], [e.task for e in train_eps]))
    if set(own_views) & set(variants):  # only then: a pass over the training episodes, maybe a copy
        own = [i for i, e in enumerate(train_eps) if "of_episode" not in e.extra]
        if len(own) < len(train_eps):
            own_table = (tables["train"].rows(torch.tensor(own)), [train_eps[i].task for i in own])
            training.update({v: own_table for v in own_views if v in variants})

    def models(on_epoch=None):  # (decoder, seed, model, history) of each variant's seeds, in order
        jobs = [Job(dataclasses.replace(preset.decoder, variant=v), seed, VARIANT_NAMES[v], *training[v])
                for v in variants for seed in seeds]
        return trained(jobs, preset.train, tables["valid"], parallel=parallel_seeds,
                       device=pool.device, pool=pool, precision=precision, group=group,
                       progress=show, on_epoch=on_epoch)

    if group is not None and not group.main:  # the same models, in the same order; process 0 writes
        for _ in models():
            pass
        return {}
    log.info(f"device: {describe(pool.device, precision)}"
             + (f" × {group.world} processes (torchrun)" if group is not None else ""))
    st = cache.stats
    log.info(f"features: {st['hits']} cache hits, {st['misses']} computed"
             + (f", {st['reused']} reused within this run" if st["reused"] else "")
             + (f", {st['corrupt']} corrupt entries recomputed" if st["corrupt"] else ""))
    if preset.representation.nr:
        missing = sum(t.narratives_missing for t in tables.values())
        log.info(f"narratives: {missing} of {2 * sum(len(t) for t in tables.values())} images have none "
            "(narrative missing: zero NR features)")
    test_eps = ds.splits.get("test")
    meta_base = {"backbones": pool.ids(),
                 "dataset": {"root": str(ds.root), "fingerprint": fingerprint(ds)}}
    summary = {"preset": preset.name, "representations": preset.representation.used(preset.train.unfreeze),
               "device": describe(pool.device, precision), "processes": 1 if group is None else group.world,
               "seeds": list(seeds), "models": {}}
    with writing(out / "metrics.jsonl"):
        epochs = EpochLog(out, log_to)
    results = models(lambda variant, seed: _logged(epochs, variant, seed))  # a generator: nothing trains yet

    assess = Assessor(tables, ds, pool, cache, precision, preset, ood)

    try:
        test_probs = {}  # (variant, seed) → P(success) per test episode: reports and paired comparisons
        for variant in variants:
            decoder = dataclasses.replace(preset.decoder, variant=variant)
            vpreset = dataclasses.replace(preset, decoder=decoder)
            vdir = out if variant == variants[0] else out / variant
            runs, trained_models = [], []
            for _, seed, model, hist in (next(results) for _ in seeds):
                tcfg = dataclasses.replace(preset.train, seed=seed)
                run = {"seed": seed, "valid_accuracy": hist["best"]["valid_accuracy"],
                       "best_epoch": hist["best"]["epoch"], "temperature": hist["temperature"],
                       "decoder_weights": hist["decoder_weights"]}
                measured, meta, probs = assess(model, hist["temperature"])
                run.update(measured)
                if probs is not None:
                    test_probs[variant, seed] = probs
                ckpt = model.save_pretrained(vdir / f"seed{seed}" / "checkpoint",
                                             dataclasses.replace(vpreset, train=tcfg).to_dict(),
                                             {**meta_base, **meta, "history": hist["history"], "metrics": dict(run)})
                run["checkpoint"] = str(ckpt)
                runs.append(run)
                if variant == variants[0] and not preset.train.unfreeze:  # kept for the seed ensemble
                    trained_models.append(model)
            best = max(runs, key=lambda r: r["valid_accuracy"])  # selection never looks at test
            copy_dir(best["checkpoint"], vdir / "checkpoint")
            entry = {"name": VARIANT_NAMES[variant], "train_episodes": len(training[variant][0]),
                     "selected_seed": best["seed"],
                     "valid_accuracy": mean_std([r["valid_accuracy"] for r in runs]),
                     "runs": [{k: v for k, v in r.items() if k != "test"} for r in runs]}
            if test_eps:
                entry["test_accuracy"] = mean_std([r["test"]["accuracy"] for r in runs])
                swaps = [swap_accuracy(r["test"]) for r in runs]
                if None not in swaps:
                    entry["test_swap_accuracy"] = mean_std(swaps)
                sens = [r["test"]["instruction_sensitivity"] for r in runs]
                if all(x["n"] for x in sens):
                    entry["test_instruction_sensitivity"] = {k: mean_std([x[k] for x in sens])
                                                             for k in ("mean_drop", "flip_rate")}
                entry["selected_test"] = best["test"]
                save_report(best["test"], vdir / "test_report.json", test_eps, test_probs[variant, best["seed"]])
            if ood:
                entry["held_out"] = {s: held_out_summary([r["held_out"][s] for r in runs]) for s in ood}
            # The run's model only (its baselines are reported per seed); not of fine-tuned
            # backbones (each member would carry its own copy)
            if variant == variants[0] and len(runs) > 1 and not preset.train.unfreeze:
                entry["ensemble"] = seed_ensemble(trained_models, [r["temperature"] for r in runs],
                                                  [r["seed"] for r in runs], vdir / "ensemble", vpreset.to_dict(),
                                                  meta_base, assess)
            summary["models"][variant] = entry
    finally:
        results.close()  # stops the workers of an interrupted run
        epochs.close()
    if test_eps and "contrastive" in variants:
        summary["comparisons"] = paired_comparisons(test_probs, [e.label for e in test_eps], variants, seeds)
    atomic_write_json(out / "train_report.json", summary)
    # features: every split's, computed or read back; models: training, evaluating and saving them.
    # Returned, not in the report: a run resumed after a kill writes the uninterrupted run's bytes.
    return {**summary, "timing_s": {"features": round(t_features, 1),
                                    "models": round(time.time() - started - t_features, 1)}}


def held_out_splits(ds: Dataset) -> list[str]:
    """The held-out splits (cameras, tasks, platform training never saw) reported beside test."""
    return [s for s in OOD_SPLITS if ds.splits.get(s) and all(e.label is not None for e in ds.split(s))]


@dataclasses.dataclass
class Assessor:
    """Measures a trained model on a run's feature tables (valid, test, the held-out splits):
    what its checkpoint records."""

    tables: dict
    ds: Dataset
    pool: BackbonePool
    cache: FeatureCache
    precision: str
    preset: Preset
    ood: list[str]

    def __call__(self, model, temperature: float) -> tuple[dict, dict, np.ndarray | None]:
        """(its metrics: test, held-out splits; its calibration and decision fields; its
        P(success) per test episode, None without a test split)."""
        tables, precision, test_eps = self.tables, self.precision, self.ds.splits.get("test")
        valid = validation_scores(model, tables["valid"], temperature, precision)
        meta = {"temperature": temperature, "validation": valid, "operating_points": operating_points(valid),
                **choose_stream_confirm(model, self.pool, temperature, self.ds.split("valid"), self.cache, precision,
                                        self.preset)}
        measured, probs = {}, None
        if test_eps:
            probs = probs_from_logits(predict_logits(model, tables["test"], precision=precision), temperature)
            points = realised_table(STANDARD, valid["label"], valid["p_success"], [e.label for e in test_eps], probs)
            sensitivity = instruction_sensitivity(model, tables["test"], [e.task for e in test_eps], temperature,
                                                  THRESHOLD, precision)
            measured["test"] = episode_report(test_eps, probs, THRESHOLD, {"operating_points": points,
                                                                         "instruction_sensitivity": sensitivity})
        for split in self.ood:
            measured.setdefault("held_out", {})[split] = held_out_scores(model, tables[split], self.ds.split(split),
                                                                         temperature, precision)
        return measured, meta, probs


def seed_ensemble(models, temperatures: list[float], seeds: list, folder: Path, preset: dict, meta_base: dict,
                  assess: Assessor, about: dict | None = None) -> dict:
    """The models as one SeedEnsemble, its temperature fitted on validation, measured like each
    seed and saved at `folder` (config "ensemble": members, seeds and `about`); returns its
    summary entry."""
    ens = SeedEnsemble.of(models, temperatures)
    valid = assess.tables["valid"]
    temperature = fit_temperature(predict_logits(ens, valid, precision=assess.precision), valid.labels)
    measured, meta, _ = assess(ens, temperature)
    correct = (np.array(meta["validation"]["p_success"]) >= THRESHOLD) == np.array(meta["validation"]["label"])
    entry = {"seeds": list(seeds), "valid_accuracy": float(correct.mean()), "temperature": temperature, **measured}
    ckpt = ens.save_pretrained(folder, preset, {**meta_base, **meta, "metrics": dict(entry),
                                                "ensemble": {"members": len(models), "seeds": list(seeds), **(about or {})}})
    summary = {"seeds": list(seeds), "valid_accuracy": entry["valid_accuracy"], "checkpoint": str(ckpt)}
    if "test" in measured:
        summary["test_accuracy"] = measured["test"]["accuracy"]
        summary["test_swap_accuracy"] = swap_accuracy(measured["test"])
    if "held_out" in measured:
        summary["held_out"] = {s: {k: v for k, v in h.items() if k in ("n", "accuracy", "auroc", "ece")}
                               for s, h in measured["held_out"].items()}
    return summary


def _logged(epochs: EpochLog, variant: str, seed: int):
    """The epoch log's writer of one model; a full disk under it is one line naming the log."""
    write = epochs.writer(variant, seed)

    def on_epoch(record: dict) -> None:
        with writing(epochs.path):
            write(record)
    return on_epoch


def held_out_scores(model, table, episodes, temperature: float, precision: str) -> dict:
    """A held-out split's headline figures (its full report: spom eval --split)."""
    probs = probs_from_logits(predict_logits(model, table, precision=precision), temperature)
    r = episode_report(episodes, probs, THRESHOLD)
    return {"n": r["n"], "accuracy": r["accuracy"], "auroc": r["auroc"], "ece": r["ece"],
            **{f"per_{what}": {k: v["accuracy"] for k, v in r[f"per_{what}"].items()}
               for what in ("camera", "task", "platform") if r.get(f"per_{what}")}}


def held_out_summary(scores: list[dict]) -> dict:
    """Mean ± std over seeds of a held-out split's figures (AUROC left out where one class only)."""
    out = {"n": scores[0]["n"]}
    for k in ("accuracy", "auroc", "ece"):
        if None not in (values := [x[k] for x in scores]):
            out[k] = mean_std(values)
    for k in ("per_camera", "per_task", "per_platform"):  # accuracy per camera / task / platform, over seeds
        if k in scores[0]:
            out[k] = {name: mean_std([x[k][name] for x in scores]) for name in scores[0][k]}
    return out


def validation_scores(model, table, temperature: float, precision: str) -> dict:
    """The calibrated P(success) and label of every validation episode, as the checkpoint keeps
    them: every operating point is chosen from these (spom.operating)."""
    probs = probs_from_logits(predict_logits(model, table, precision=precision), temperature)
    return {"p_success": [round(float(p), 6) for p in probs], "label": [bool(v) for v in table.labels.tolist()]}


def operating_points(valid: dict) -> dict:
    """The standard operating points on these validation scores (for the model card and
    `GET /v1/model`); one that validation cannot reach keeps its reason."""
    return chosen_table(STANDARD, valid["label"], valid["p_success"])


def choose_stream_confirm(model, pool, temperature: float, episodes, cache, precision: str, preset: Preset) -> dict:
    """{"stream_confirm", "stream_validation"} from the validation episodes' frames (none when
    they have no frames, or when each frame would need a narrative: NR)."""
    from spom.video import choose_confirm, episode_sequences

    if not stream_frames(preset, episodes):
        return {}
    with_frames, seqs = episode_sequences(model, pool, temperature, episodes, cache, precision)
    chosen = choose_confirm(seqs, [e.label for e in with_frames], [e.extra.get("success_frame") for e in with_frames],
                            THRESHOLD)
    return {"stream_confirm": chosen["confirm"], "stream_validation": chosen}


def stream_frames(preset: Preset, episodes) -> bool:
    """Whether the stream's rule is chosen on these episodes' frames: they have frames, and no
    frame needs a narrative (NR)."""
    return not preset.representation.nr and any(e.frames for e in episodes)


def paired_comparisons(test_probs: dict, labels, variants, seeds) -> dict:
    """The λ-Repformer against each other variant on the same test episodes, pooled over seeds
    (seed s against seed s): McNemar's discordant counts and exact p-value (these models), and
    Welch's test over the seeds (these recipes; spom.metrics.seed_test). A mean ± std gap
    between models can be chance; this says how likely."""
    labels = np.asarray(labels, dtype=bool)
    correct = {v: np.stack([(test_probs[v, s] >= THRESHOLD) == labels for s in seeds])  # seeds × episodes
               for v in variants}
    a = correct["contrastive"]
    return {v: {"a": VARIANT_NAMES["contrastive"], "b": VARIANT_NAMES[v],
                **mcnemar(a.reshape(-1), correct[v].reshape(-1)),
                "welch_p_value": seed_test(a, correct[v])["welch_p_value"]}
            for v in variants if v != "contrastive"}
