"""The `spom` command. Problems the user can fix print one line and exit with code 2."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from spom.errors import SpomError


def _cmd_data_metaworld(a) -> None:
    from spom.data.metaworld import build_metaworld

    out = build_metaworld(a.out, episodes=a.episodes, tasks=a.tasks, camera=a.camera, size=a.size,
                          seed=a.seed, workers=a.workers, frames=a.frames)
    print(f"wrote {out} (card: {Path(out) / 'card.json'})")


def _recipe_config(a):
    from spom.data.recipe import RecipeConfig

    return RecipeConfig(seed=a.seed, max_episodes=a.max_episodes, max_positives=a.max_positives,
                        split_sizes=tuple(a.split_sizes), frames=a.frames, cleansing=a.cleansing)


def _cmd_data_rt1(a) -> None:
    from spom.data.rt1 import build_rt1

    out = build_rt1(a.source, a.out, a.format, _recipe_config(a), split=a.split, camera=a.camera,
                    success_column=a.success_column)
    print(f"wrote {out} (card: {Path(out) / 'card.json'})")


def _cmd_data_lerobot(a) -> None:
    from spom.data.lerobot import LeRobotSource
    from spom.data.recipe import build

    source = LeRobotSource(a.source, camera=a.camera, success=a.success_column)
    out = build(source, a.out, _recipe_config(a), Path(a.source).resolve().name)
    print(f"wrote {out} (card: {Path(out) / 'card.json'})")


def _cmd_data_import(a) -> None:
    from spom.data.manifest import import_manifest

    out = import_manifest(a.manifest, a.out, link=a.link, default_split=a.split)
    print(f"wrote {out} (card: {Path(out) / 'card.json'})")


def _read(a):
    from spom.data.layout import problems_summary, read_dataset

    ds = read_dataset(a.data, strict=a.strict)
    if ds.problems:
        print(f"{a.data}: {problems_summary(ds)} (--strict makes this an error)", file=sys.stderr)
    return ds


def _cmd_train(a) -> None:
    from spom.experiment import train_run
    from spom.metrics import format_mean_std
    from spom.model.config import ablate, get_preset
    from spom.paths import default_cache_dir

    preset = get_preset(a.preset)
    if a.slots is not None or a.sr is not None:
        preset = ablate(preset, _csv(a.slots), _csv(a.sr))
    if a.epochs is not None:
        if a.epochs < 1:
            raise SpomError(f"--epochs: must be at least 1 (got {a.epochs})")
        preset = dataclasses.replace(preset, train=dataclasses.replace(preset.train, epochs=a.epochs))
    if a.attention is not None:
        preset = dataclasses.replace(preset, decoder=dataclasses.replace(preset.decoder, attention=a.attention))
    if a.backbone_lr is not None and a.unfreeze is None:
        raise SpomError("--backbone-lr: only with --unfreeze (frozen backbones are not trained)")
    if a.unfreeze is not None:  # named backbones, or every image backbone of the representation
        names = a.unfreeze or preset.representation.image_backbones()
        if not names:
            raise SpomError("--unfreeze: this representation has no image backbone")
        lr = preset.train.backbone_lr if a.backbone_lr is None else a.backbone_lr
        preset = dataclasses.replace(preset, train=dataclasses.replace(preset.train, unfreeze=list(names),
                                                                       backbone_lr=lr))
    ds = _read(a)
    summary = train_run(ds, a.out, preset, seeds=a.seeds, cache_dir=a.cache or default_cache_dir())
    m = summary["models"]["contrastive"]
    line = f"valid accuracy {format_mean_std(m['valid_accuracy'])}"
    if "test_accuracy" in m:
        line += f", test accuracy {format_mean_std(m['test_accuracy'])} over seeds {a.seeds}"
    print(line)
    print(f"representations used: {json.dumps(summary['representations'])}")
    print(f"checkpoint: {Path(a.out) / 'checkpoint'} (seed {m['selected_seed']}, best validation)")


def _csv(value: str | None) -> list[str] | None:
    return None if value is None else [v.strip() for v in value.split(",") if v.strip()]


def _cmd_eval(a) -> None:
    from spom.evaluate import episode_report, save_predictions, save_report
    from spom.features.cache import FeatureCache
    from spom.paths import default_cache_dir
    from spom.predict import Predictor

    pred = Predictor.load(a.checkpoint)
    ds = _read(a)
    episodes = ds.split(a.split)
    if not episodes:
        raise SpomError(f"{a.data}: split '{a.split}' holds no valid episodes")
    unlabelled = [e.id for e in episodes if e.label is None]
    if unlabelled and not a.no_labels:
        raise SpomError(f"{a.data}: episode {unlabelled[0]} has no label ('succeeded' is null); "
                        "use --no-labels to only predict")
    probs = pred.predict_episodes(episodes, FeatureCache(a.cache or default_cache_dir()))
    extra = {"representations": pred.representations, "checkpoint": str(a.checkpoint),
             "data": str(a.data), "split": a.split}
    if a.no_labels:
        save_predictions(a.report, episodes, probs, pred.threshold, extra)
        print(f"wrote predictions for {len(episodes)} episodes to {a.report}")
        return
    report = episode_report(episodes, probs, pred.threshold, extra)
    files = save_report(report, a.report, episodes, probs)
    print(f"accuracy {report['accuracy']:.4f} (95% CI {report['accuracy_ci95'][0]:.4f}-"
          f"{report['accuracy_ci95'][1]:.4f}), auroc {report['auroc']}, ece {report['ece']:.4f}, n {report['n']}")
    print(f"representations used: {json.dumps(pred.representations)}")
    print("wrote " + ", ".join(str(f) for f in files))


def _cmd_predict(a) -> None:
    from spom.predict import Predictor

    if not a.instruction.strip():
        raise SpomError("--instruction: empty or whitespace-only instruction")
    pred = Predictor.load(a.checkpoint)
    p = pred.predict(a.instruction, a.before, a.after, a.narrative_before, a.narrative_after)
    if a.json:
        print(json.dumps({"p_success": p, "success": p >= pred.threshold, "threshold": pred.threshold,
                          "representations": pred.representations}))
    else:
        print(f"{p:.4f}")


def _cmd_narrate(a) -> None:
    from spom.narration import create_narrator
    from spom.narration.cache import narrate_dataset
    from spom.paths import default_cache_dir

    if a.workers < 1:
        raise SpomError(f"--workers: must be at least 1 (got {a.workers})")
    narrator = create_narrator(a.narrator, base_url=a.base_url, api_key_env=a.api_key_env)
    ds = _read(a)
    for s in a.split or []:
        ds.split(s)  # an unknown split is an error before any call
    done, info = narrate_dataset(ds, narrator, a.cache or default_cache_dir(), a.split,
                                 retry_failed=a.retry_failed, workers=a.workers)
    reasons = sorted({r for r in done.errors if r})
    for r in reasons[:5]:
        print(f"narration failed: {r}", file=sys.stderr)
    if len(reasons) > 5:
        print(f"... and {len(reasons) - 5} more failure reasons", file=sys.stderr)
    print(f"{done.summary()} (distinct image+prompt pairs; failed ones have narrative missing)")
    print(f"wrote narratives ({narrator.id}) into {info}")


def _cmd_demo(a) -> None:
    from spom.demo import run_demo

    run_demo(a.out, episodes=a.episodes, seeds=a.seeds, epochs=a.epochs)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="spom", description="Success prediction for robot manipulation "
                                "(Contrastive λ-Repformer).")
    sub = p.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="build datasets").add_subparsers(dest="source", required=True)
    mw = data.add_parser("metaworld", help="SP-MW: success prediction data from Meta-World rollouts")
    mw.add_argument("--out", required=True)
    mw.add_argument("--episodes", type=int, default=200)
    mw.add_argument("--tasks", nargs="+", default=None)
    mw.add_argument("--camera", nargs="+", default=["corner"],
                    help="one or more cameras; with several, each episode uses one of them")
    mw.add_argument("--size", type=int, default=224)
    mw.add_argument("--seed", type=int, default=0)
    mw.add_argument("--workers", type=int, default=2)
    mw.add_argument("--frames", type=int, default=16, help="video frames per test episode")
    mw.set_defaults(func=_cmd_data_metaworld)

    def recipe_args(q):  # the SP-RT-1 recipe (spom.data.recipe)
        q.add_argument("--source", required=True)
        q.add_argument("--out", required=True)
        q.add_argument("--success-column", default=None,
                       help="frame column (value at the last frame) or episode field giving success")
        q.add_argument("--cleansing", default=None,
                       help="file listing source episodes whose negative label is wrong")
        q.add_argument("--max-episodes", type=int, default=None)
        q.add_argument("--max-positives", type=int, default=None)
        q.add_argument("--split-sizes", type=int, nargs=3, default=[11915, 1000, 1000],
                       metavar=("TRAIN", "VALID", "TEST"), help="proportions, scaled to the total")
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--frames", type=int, default=0, help="evenly spaced video frames per episode")

    rt = data.add_parser("rt1", help="SP-RT-1 from RT-1 (fractal20220817_data), RLDS or LeRobot")
    recipe_args(rt)
    rt.add_argument("--format", choices=["rlds", "lerobot"], default="rlds")
    rt.add_argument("--split", default="train", help="RLDS split to read")
    rt.add_argument("--camera", default="observation.images.image", help="LeRobot camera key")
    rt.set_defaults(func=_cmd_data_rt1)

    lr = data.add_parser("lerobot", help="success prediction data from any LeRobot dataset")
    recipe_args(lr)
    lr.add_argument("--camera", required=True, help="camera key, e.g. observation.images.top")
    lr.set_defaults(func=_cmd_data_lerobot)

    im = data.add_parser("import", help="your own data from a CSV / JSON-lines manifest")
    im.add_argument("--manifest", required=True)
    im.add_argument("--out", required=True)
    im.add_argument("--link", action="store_true", help="symlink images instead of copying")
    im.add_argument("--split", default="test", help="split of rows without one")
    im.set_defaults(func=_cmd_data_import)

    def dataset_args(q):
        q.add_argument("--data", required=True, help="dataset folder (SP-RT-1 or SP-HSR layout)")
        q.add_argument("--strict", action="store_true", help="malformed episodes are an error")
        q.add_argument("--cache", default=None, help="feature cache folder (default: $SPOM_CACHE or ~/.cache/spom/features)")

    tr = sub.add_parser("train", help="train on cached frozen features (or fine-tune with --unfreeze)")
    dataset_args(tr)
    tr.add_argument("--out", required=True)
    tr.add_argument("--preset", default="offline",
                    help="a built-in preset (offline, paper, paper-offline, dinov2-small-siglip) or a .toml file")
    tr.add_argument("--slots", default=None, help="ablation: keep only these of sr,ar,nr (e.g. sr,ar)")
    tr.add_argument("--sr", default=None,
                    help="ablation: the SR sources, e.g. clip-rn101:grid,vit-b16-in21k:cls")
    tr.add_argument("--seeds", type=int, nargs="+", default=[0])
    tr.add_argument("--epochs", type=int, default=None)
    tr.add_argument("--attention", choices=["cross", "self"], default=None,
                    help="decoder attention (default: the preset's; 'self' is the paper's ablation)")
    tr.add_argument("--unfreeze", nargs="*", default=None, metavar="BACKBONE",
                    help="fine-tune these image backbones end to end (none named: all); slow, no feature cache")
    tr.add_argument("--backbone-lr", type=float, default=None,
                    help="learning rate of unfrozen backbones (default: the preset's, 1e-5)")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("eval", help="evaluate a checkpoint on a dataset split")
    ev.add_argument("--checkpoint", required=True)
    dataset_args(ev)
    ev.add_argument("--split", default="test")
    ev.add_argument("--report", required=True, help="JSON report path (PNGs are written next to it)")
    ev.add_argument("--no-labels", action="store_true", help="only predict; write p_success per episode")
    ev.set_defaults(func=_cmd_eval)

    pr = sub.add_parser("predict", help="P(success) for one instruction and image pair")
    pr.add_argument("--checkpoint", required=True)
    pr.add_argument("--instruction", required=True)
    pr.add_argument("--before", required=True)
    pr.add_argument("--after", required=True)
    pr.add_argument("--narrative-before", default=None)
    pr.add_argument("--narrative-after", default=None)
    pr.add_argument("--json", action="store_true")
    pr.set_defaults(func=_cmd_predict)

    na = sub.add_parser("narrate", help="describe every before/after image (NR text) into the cache and info file")
    dataset_args(na)
    na.add_argument("--narrator", required=True,
                    help="hf:<model id or folder> | openai:<model> | gemini:<model>")
    na.add_argument("--base-url", default=None, help="API server (default: $OPENAI_BASE_URL / "
                    "$GEMINI_BASE_URL, else the official one), e.g. http://localhost:11434/v1 for Ollama")
    na.add_argument("--api-key-env", default=None,
                    help="environment variable holding the key (default OPENAI_API_KEY; GEMINI_API_KEY or GOOGLE_API_KEY)")
    na.add_argument("--split", nargs="+", default=None, help="splits to narrate (default: all)")
    na.add_argument("--workers", type=int, default=4, help="parallel API calls (a local model uses one)")
    na.add_argument("--retry-failed", action="store_true", help="ask again for images whose narration failed before")
    na.set_defaults(func=_cmd_narrate)

    de = sub.add_parser("demo", help="the main job: build SP-MW, train, evaluate, predict")
    de.add_argument("--out", default="runs/demo")
    de.add_argument("--episodes", type=int, default=None)
    de.add_argument("--seeds", type=int, nargs="+", default=None)
    de.add_argument("--epochs", type=int, default=None)
    de.set_defaults(func=_cmd_demo)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except SpomError as e:
        print(f"spom: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("spom: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
