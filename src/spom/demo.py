"""`spom demo`: the whole method on the embedded default, offline, in minutes on a CPU.

Builds a small SP-MW dataset from Meta-World rollouts (each training rollout seen from its camera
and from one drawn around the table) and a smaller SP-Panda one (another robot and simulator),
mixes them with SP-Panda held out whole, extracts frozen features once, trains the offline
λ-Repformer and two sanity models on the same features (instruction + after image;
instruction only), evaluates all on test and on every held-out split (unseen cameras, unseen
tasks, the unseen platform), and leaves DIR/checkpoint and DIR/report.json.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import torch

from spom import demo_recipe as recipe
from spom.atomic import atomic_write_json
from spom.data.layout import read_dataset
from spom.evaluate import swap_accuracy
from spom.metrics import format_mean_std, format_paired
from spom.operating import describe_realised
from spom.presets import get_preset


def run_demo(out, episodes: int | None = None, seeds=None, epochs: int | None = None, device="auto",
             precision: str = "fp32") -> dict:
    from spom.data.metaworld import DEFAULT_HELDOUT_TASKS, build_metaworld
    from spom.data.mix import PLATFORM_SPLIT, mix_datasets
    from spom.data.panda import build_panda
    from spom.device import resolve_device
    from spom.experiment import train_run
    from spom.predict import Predictor

    out = Path(out)
    seeds = tuple(seeds or recipe.SEEDS)
    t0 = time.time()
    episodes = episodes or recipe.EPISODES
    mw = build_metaworld(out / "sp-mw", episodes=episodes, seed=0, heldout_cameras=recipe.HELDOUT_CAMERAS,
                         heldout_tasks=DEFAULT_HELDOUT_TASKS, orbit_views=recipe.ORBIT_VIEWS,
                         heldout_paraphrases=True)
    # no videos: SP-Panda serves only as the zero-shot test (its videos would be 2/3 of its renders)
    panda = build_panda(out / "sp-panda", episodes=max(10, episodes // recipe.PANDA_SHARE), seed=0, frames=0)
    # trained on SP-MW alone: every SP-Panda rollout is a zero-shot test (split test-platform)
    ds = read_dataset(mix_datasets([mw, panda], out / "data", test_platform="panda-gym", link=True,
                                    replace_stale=True), strict=True)
    t_data = time.time() - t0
    preset = get_preset("offline")
    preset = dataclasses.replace(preset, train=dataclasses.replace(preset.train, epochs=epochs or recipe.EPOCHS))
    # On CPUs, the nine models train side by side, one thread each: as fast as one after another
    # on all the threads (benchmarks/bench_seeds.py), and each model's bytes the same on any
    # machine of as many cores.
    parallel = resolve_device(device).type == "cpu" and torch.get_num_threads() > 1
    summary = train_run(ds, out, preset, seeds=seeds,
                        variants=("contrastive", *recipe.SANITY), cache_dir=out / "cache",
                        device=device, precision=precision, parallel_seeds=parallel, own_views=recipe.SANITY)
    counts = {e["name"]: e["train_episodes"] for e in summary["models"].values()}
    print("\ntraining episodes: " + ", ".join(f"{name} {n}" for name, n in counts.items())
          + " (the sanity models: each rollout from its own camera only)")
    print(f"SP-MW test split, {len(ds.split('test'))} episodes, mean ± std over seeds {list(seeds)}:")
    for entry in summary["models"].values():
        print(f"  {entry['name']:<22} accuracy {format_mean_std(entry['test_accuracy'])}   "
              f"swap accuracy {_fmt(entry.get('test_swap_accuracy'))}")
    ensemble = summary["models"]["contrastive"].get("ensemble")  # with two seeds or more
    if ensemble:
        swaps = ensemble["test_swap_accuracy"]
        print(f"  {'λ-Repformer ensemble':<22} accuracy {100 * ensemble['test_accuracy']:.2f}           "
              f"swap accuracy {'n/a' if swaps is None else f'{100 * swaps:.2f}'}   "
              f"(one model: the {len(ensemble['seeds'])} seeds' mean P(success), {ensemble['checkpoint']})")
    for split, held in summary["models"]["contrastive"].get("held_out", {}).items():
        name = "SP-Panda" if split == PLATFORM_SPLIT else "SP-MW"
        print(f"{name} {split} split (held out: {describe_held_out(ds, split)}), {held['n']} episodes:")
        for entry in summary["models"].values():
            h = entry["held_out"][split]
            print(f"  {entry['name']:<22} accuracy {format_mean_std(h['accuracy'])}"
                  + (f"   AUROC {format_mean_std(h['auroc'], pct=False)}" if "auroc" in h else ""))
        if ensemble:
            h = ensemble["held_out"][split]
            print(f"  {'λ-Repformer ensemble':<22} accuracy {100 * h['accuracy']:.2f}"
                  + (f"           AUROC {h['auroc']:.4f}" if h.get("auroc") is not None else ""))
    main = summary["models"]["contrastive"]
    print(f"instruction-swap accuracy (λ-Repformer): {_fmt(main.get('test_swap_accuracy'))}")
    print("instruction sensitivity (each successful test episode asked again with another task's instruction):")
    for entry in summary["models"].values():
        sens = entry.get("test_instruction_sensitivity")
        print(f"  {entry['name']:<22} " + (f"P(success) drops by {format_mean_std(sens['mean_drop'], pct=False)}, "
                                           f"flip rate {format_mean_std(sens['flip_rate'])} %" if sens else "n/a"))
    for c in summary["comparisons"].values():
        print(f"paired, over seeds: {c['only_a_correct']} test episodes right only for {c['a']}, "
              f"{c['only_b_correct']} only for {c['b']} ({format_paired(c['p_value'], c['welch_p_value'])})")

    print("operating points (chosen on validation; realised on test by the selected seed):")
    for name, r in main["selected_test"]["operating_points"].items():
        print("  " + describe_realised(r))

    pred = Predictor.load(out / "checkpoint", device, precision)
    test = ds.split("test")
    ep = next((e for e in test if e.failure_mode == "instruction_swap"), test[0])
    p = pred.predict(ep.instruction, ep.before, ep.after)
    print(f"example: {ep.id} '{ep.instruction}' (task {ep.task}, actually "
          f"{'success' if ep.label else ep.failure_mode}) → P(success) = {p:.3f}")
    print(f"device: {pred.device}")
    print(f"representations used: SR {pred.representations['SR']}, AR {pred.representations['AR'] or 'none'}, "
          f"NR {pred.representations['NR'] or 'none'}, language {pred.representations['language']}")

    report = {**main["selected_test"], "model": main["name"], "representations": summary["representations"],
              "device": summary["device"],
              "swap_accuracy": swap_accuracy(main["selected_test"]),
              "seeds": {name: {k: entry[k] for k in ("train_episodes", "test_accuracy", "test_swap_accuracy",
                                                     "test_instruction_sensitivity", "valid_accuracy", "held_out", "ensemble")
                        if k in entry} for name, entry in summary["models"].items()},
              "comparisons": summary["comparisons"],
              "example": {"episode": ep.id, "instruction": ep.instruction, "p_success": p},
              "timing_s": {"data": round(t_data, 1), **summary["timing_s"], "total": round(time.time() - t0, 1)}}
    atomic_write_json(out / "report.json", report)
    print(f"wrote {out / 'report.json'} and {out / 'checkpoint'} in {time.time() - t0:.0f} s")
    return report


def describe_held_out(ds, split: str) -> str:
    if split == "test-paraphrase":
        return "instructions in sentences training never read"
    field = {"test-camera": "camera", "test-task": "task", "test-platform": "platform"}[split]
    names = sorted({str(e.extra.get(field, "?")) for e in ds.split(split)})
    return f"{field}s " + ", ".join(names)


def _fmt(ms: dict | None) -> str:
    return format_mean_std(ms) if ms else "n/a (no instruction swaps in test)"
