"""Running a table's (row, seed) cells on a dataset's fixed splits. Every model row reads its
features through one feature cache, and rows with the same representation share the tables in
memory. A finished cell is OUT/cells/<row>/seed<k>.json (beside it seed<k>_errors.html / .png,
its most confident errors: spom.sheet), written atomically: a rerun keeps it
(when the row, its preset, the dataset and the seed are unchanged) and runs only what is missing."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from spom.atomic import atomic_write_json
from spom.bench.tables import Row, Table, sr_backbone_rows
from spom.data.layout import Dataset, fingerprint
from spom.errors import SpomError
from spom.runlog import log
from spom.sheet import write_error_sheet

THRESHOLD = 0.5


class NotRun(Exception):
    """A row that cannot run here (no server or key, a slot the preset lacks): its reason."""


@dataclass
class Bench:
    ds: Dataset
    out: Path
    cache_dir: Path
    preset: str = "offline"  # for model rows that name none (and a table that names none)
    device: object = "cpu"
    precision: str = "fp32"
    progress: bool = True
    max_cell_minutes: float = 60.0  # a model row projected to train longer a seed is not run (0: no limit)
    _tables: dict = field(default_factory=dict)  # representation → (tables, pool): shared by rows

    def cell_path(self, row: Row, seed: int) -> Path:
        return self.out / "cells" / row.slug / f"seed{seed}.json"


def expand(table: Table, preset_name: str) -> Table:
    """sr-backbones: its rows are the preset's SR sources, one at a time."""
    if table.name != "sr-backbones" or table.rows:
        return table
    from spom.presets import get_preset

    return dataclasses.replace(table, rows=sr_backbone_rows(get_preset(table.preset or preset_name).representation.sr))


def row_preset(bench: Bench, table: Table, row: Row):
    """The row's preset with its ablations, --unfreeze and `set` overrides applied (as `spom train`
    orders them); NotRun where the row asks for a slot this preset or dataset cannot fill."""
    from spom.experiment import resolve_representation
    from spom.presets import ablate, apply_settings, get_preset

    name = row.preset or table.preset or bench.preset
    preset = get_preset(name)
    if row.model is not None:  # another preset's decoder and training, on this preset's representation
        model = get_preset(row.model)
        preset = dataclasses.replace(preset, decoder=model.decoder, train=model.train)
    if row.slots is not None:
        rep = preset.representation
        if "ar" in row.slots and not rep.ar:
            raise NotRun(f"not available in this preset ({preset.name} has no AR source)")
        if "nr" in row.slots and not resolve_representation(preset, bench.ds).representation.nr:
            raise NotRun("not available here: NR needs narratives in the dataset (spom narrate) or a narrator "
                         f"in the preset ({preset.name} has none)" if rep.nr else
                         f"not available in this preset ({preset.name} has no NR source)")
    if row.slots is not None or row.sr is not None:
        preset = ablate(preset, row.slots, row.sr)
    if row.unfreeze is not None:
        names = row.unfreeze or preset.representation.image_backbones()
        if not names:
            raise NotRun("not available in this preset: no image backbone to unfreeze")
        preset = dataclasses.replace(preset, train=dataclasses.replace(preset.train, unfreeze=list(names)))
    preset = apply_settings(preset, row.set)
    if row.variant is not None:
        preset = dataclasses.replace(preset, decoder=dataclasses.replace(preset.decoder, variant=row.variant))
    return resolve_representation(preset, bench.ds)


def cell_key(row: Row, preset, ds: Dataset, seed: int) -> str:
    """What a cell's result depends on: a kept cell with another key is run again."""
    blob = {"row": row.spec(), "preset": preset.to_dict() if preset is not None else None,
            "dataset": fingerprint(ds), "seed": seed}
    return hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _tables(bench: Bench, preset):
    from spom.experiment import load_tables
    from spom.representation.pool import BackbonePool

    key = json.dumps([preset.representation.to_dict(), preset.train.unfreeze], sort_keys=True)
    if key not in bench._tables:
        pool = BackbonePool(preset.representation, preset.train.unfreeze, device=bench.device,
                            precision=bench.precision)
        if preset.train.unfreeze:
            pool.check_fine_tunable()
        tables, pool, _ = load_tables(bench.ds, preset, bench.cache_dir, progress=bench.progress, pool=pool)
        bench._tables[key] = (tables, pool)
    return bench._tables[key]


def _result(test, probs, correct, report: dict, sensitivity: dict | None, extra: dict | None = None) -> dict:
    """correct None: P(success) at the threshold against the labels (a judge brings its own:
    its abstentions are wrong)."""
    from spom.evaluate import swap_accuracy

    if correct is None:
        correct = (np.asarray(probs) >= THRESHOLD) == np.array([e.label for e in test])

    metrics = {"n": report["n"], "accuracy": float(np.mean(correct)), "auroc": report["auroc"], "ece": report["ece"],
               "swap_accuracy": swap_accuracy(report),
               "per_failure_mode": {k: v["accuracy"] for k, v in report["per_failure_mode"].items()},
               "instruction_sensitivity": sensitivity}
    return {"episodes": [e.id for e in test], "labels": [bool(e.label) for e in test],
            "p_success": [round(float(p), 6) for p in probs], "correct": [bool(c) for c in correct],
            "metrics": metrics, **({"extra": extra} if extra else {})}


def run_model(bench: Bench, preset, row: Row, seed: int) -> dict:
    from spom.evaluate import episode_report, instruction_sensitivity
    from spom.experiment import cost_warning
    from spom.train import fit, predict_logits, probs_from_logits, projected_seconds

    ds = bench.ds
    if preset.train.unfreeze:
        log.warning(cost_warning(preset.train.unfreeze, len(ds.split("train")), len(ds.split("valid")),
                                 preset.train.epochs, 1))
    tables, pool = _tables(bench, preset)
    cfg = dataclasses.replace(preset.train, seed=seed)
    limit = 60 * bench.max_cell_minutes or None
    projected, step_s, at_least = projected_seconds(preset.decoder, cfg, tables["train"], tables["valid"], pool,
                                                    pool.device, bench.precision, limit)
    if limit and projected > limit:
        raise NotRun(f"would train {'at least' if at_least else 'about'} {_duration(projected)} a seed on "
                     f"{pool.device} (a step of {4 if at_least else cfg.batch_size} episodes took {step_s:.1f} s), "
                     f"over --max-cell-minutes {bench.max_cell_minutes:g}; run it on a GPU or raise the limit")
    model, hist = fit(preset.decoder, cfg, tables["train"], tables["valid"], [e.task for e in ds.split("train")],
                      bench.progress, desc=f"{row.name} seed {seed}", pool=pool, device=pool.device,
                      precision=bench.precision)
    test = ds.split("test")
    probs = probs_from_logits(predict_logits(model, tables["test"], precision=bench.precision), hist["temperature"])
    sens = instruction_sensitivity(model, tables["test"], [e.task for e in test], hist["temperature"], THRESHOLD,
                                   bench.precision)
    report = episode_report(test, probs, THRESHOLD)
    return _result(test, probs, None, report, sens,
                   {"valid_accuracy": hist["best"]["valid_accuracy"], "best_epoch": hist["best"]["epoch"],
                    "temperature": hist["temperature"], "representations": preset.representation.used(
                        preset.train.unfreeze), "decoder_weights": hist["decoder_weights"],
                    "projected_train_s": round(projected, 1)})


def _duration(seconds: float) -> str:
    if seconds >= 5400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 60:.0f} min" if seconds >= 90 else f"{seconds:.1f} s"


def run_majority(bench: Bench, row: Row, seed: int) -> dict:
    from spom.evaluate import episode_report

    train = [bool(e.label) for e in bench.ds.split("train")]
    p = float(np.mean(train))  # the training frequency of success, as P(success)
    test = bench.ds.split("test")
    probs = np.full(len(test), p)
    report = episode_report(test, probs, THRESHOLD)
    return _result(test, probs, None, report,
                   {"n": 0, "mean_drop": None, "flip_rate": None, "reason": "ignores its inputs"},
                   {"p_success": p, "predicts": "success" if p >= THRESHOLD else "failure"})


def run_xiao(bench: Bench, preset, row: Row, seed: int) -> dict:
    from spom.baselines.xiao import XiaoClassifier, pooled_sources
    from spom.evaluate import episode_report

    rep = preset.representation
    images, text = pooled_sources(rep.image_sources(), rep.language)
    pooled = dataclasses.replace(preset, representation=dataclasses.replace(rep, sr=images, ar=[], nr=[],
                                                                            language=[text], narrator=None),
                                 train=dataclasses.replace(preset.train, unfreeze=[]))
    tables, _ = _tables(bench, pooled)
    clf = XiaoClassifier(images, text).fit(tables["train"], tables["valid"], seed)
    test = bench.ds.split("test")
    probs = clf.predict(tables["test"])
    sens = clf.instruction_sensitivity(tables["test"], [e.task for e in test], THRESHOLD)
    report = episode_report(test, probs, THRESHOLD)
    return _result(test, probs, None, report, sens,
                   {**clf.history, "inputs": {"images": images, "instruction": text}})


def run_judge(bench: Bench, row: Row, seed: int) -> dict:
    """A judge answers the same at every seed (temperature 0, the few-shot examples drawn once
    with seed 0, as the paper's): its cells repeat the cached answers."""
    from spom.apiclient import ApiError
    from spom.baselines.cache import JudgementCache, judgement_cache_dir
    from spom.baselines.judges import Judge, evaluate_judge, judge_report

    spec = row.baseline.removeprefix("judge:")
    try:
        judge = Judge.create(spec, style=row.style, shots=row.shots, seed=0, base_url=row.base_url,
                             api_key_env=row.api_key_env,
                             device=bench.device if spec.startswith("hf:") else None)
        run = evaluate_judge(judge, bench.ds.split("test"), bench.ds.split("train") if row.shots else None,
                             JudgementCache(judgement_cache_dir(bench.cache_dir)), progress=bench.progress)
    except (SpomError, ApiError) as e:
        raise NotRun(str(e).splitlines()[0]) from None
    report = judge_report(run)
    return _result(run.episodes, run.probs, run.correct, report,
                   {"n": 0, "mean_drop": None, "flip_rate": None, "reason": "not measured for judges"},
                   {k: report[k] for k in ("abstention_rate", "abstentions", "accuracy_answered", "auroc_from")}
                   | {"judge": report["judge"]["id"], "requests": run.counts, "answers": run.answers})


def run_cell(bench: Bench, table: Table, row: Row, seed: int) -> dict:
    preset = None if row.kind in ("majority", "judge") else row_preset(bench, table, row)
    path = bench.cell_path(row, seed)
    key = cell_key(row, preset, bench.ds, seed)
    if path.is_file():
        try:
            kept = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            kept = None  # an unreadable cell is run again
        if kept is not None and kept.get("key") == key:
            log.info(f"{row.name} seed {seed}: cached ({path})")
            return kept
        log.info(f"{row.name} seed {seed}: the row, its preset or the dataset changed since {path}; running again")
    start = time.perf_counter()
    if row.kind == "model":
        result = run_model(bench, preset, row, seed)
    elif row.kind == "xiao":
        result = run_xiao(bench, preset, row, seed)
    elif row.kind == "majority":
        result = run_majority(bench, row, seed)
    else:
        result = run_judge(bench, row, seed)
    cell = {"row": row.name, "kind": row.kind, "seed": seed, "key": key,
            "preset": preset.name if preset is not None else None, **result,
            "wall_s": round(time.perf_counter() - start, 3)}
    by_id = {e.id: e for e in bench.ds.split("test")}
    cell["error_sheet"] = write_error_sheet([by_id[i] for i in result["episodes"]], result["p_success"], THRESHOLD,
                                            path.with_suffix(""), answers=result.get("extra", {}).get("answers"))
    atomic_write_json(path, cell)  # last: a cell on disk has its sheet
    return cell


def run_table(bench: Bench, table: Table, seeds: list[int]) -> dict:
    """{row name: {"row", "cells": [...]} or {"row", "not_run": reason}}, in the table's order.
    A row that cannot run is skipped at its first cell (the command says why, one line a row);
    nothing is filled in."""
    for split in ("train", "valid", "test"):
        if not bench.ds.split(split):
            raise SpomError(f"{bench.ds.root}: a bench needs train, valid and test splits; '{split}' holds no episode")
        if any(e.label is None for e in bench.ds.split(split)):
            raise SpomError(f"{bench.ds.root}: {split} has unlabelled episodes ('succeeded' is null); "
                            "a bench is scored against labels")
    results = {r.name: {"row": r, "cells": []} for r in table.rows}
    for row in table.rows:  # a row's bad preset or `set` is an error before any cell runs
        if row.kind in ("model", "xiao"):
            try:
                row_preset(bench, table, row)
            except NotRun as e:
                results[row.name]["not_run"] = str(e)  # said once, in the command's summary
            except SpomError as e:
                raise SpomError(f"{table.source or table.name}: row {row.name!r}: {e}") from None
    cells = [(r, s) for r in table.rows for s in seeds]
    for row, seed in tqdm(cells, desc=f"bench {table.name}", unit="cell", disable=None if bench.progress else True):
        entry = results[row.name]
        if "not_run" in entry:
            continue
        try:
            entry["cells"].append(run_cell(bench, table, row, seed))
        except NotRun as e:
            entry["not_run"] = str(e)
            entry["cells"] = []
    return results
