"""`spom train`: features once through the cache, one model per seed, the best on validation kept.

The preset is a built-in name or a TOML file; `--set section.field=value` changes any config
field. A few fields have their own flags, kept for the paper's ablations (ALIASES).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from spom.cli.common import cache_dir, dataset_args, features_in_arg, read_data, refuse_overwriting_inputs, runtime_args, split_csv
from spom.errors import SpomError

# flag → the config field it sets (the same as --set field=value)
ALIASES = {"epochs": "train.epochs", "attention": "decoder.attention", "backbone_lr": "train.backbone_lr"}


def register(sub) -> None:
    tr = sub.add_parser("train", help="train on cached frozen features (or fine-tune with --unfreeze)")
    dataset_args(tr)
    tr.add_argument("--out", required=True,
                    help="run folder: checkpoint/, seed<N>/, metrics.jsonl, train_report.json")
    preset_args(tr)
    runtime_args(tr)
    tr.add_argument("--log-to", nargs="+", default=[], choices=["tensorboard"],
                    help="also write every epoch's metrics there (RUN/metrics.jsonl is always written)")
    features_in_arg(tr)
    tr.add_argument("--seeds", type=int, nargs="+", default=[0],
                    help="one model per seed; the best on validation is kept (default: %(default)s)")
    tr.add_argument("--parallel-seeds", action="store_true",
                    help="train the seeds side by side: a worker process per CUDA device, or per CPU thread "
                         "(--threads); the same models as one after another at the workers' thread count")
    tr.add_argument("--slots", default=None, help="ablation: keep only these of sr,ar,nr (e.g. sr,ar)")
    tr.add_argument("--sr", default=None, help="ablation: the SR sources, e.g. clip-rn101:grid,vit-b16-in21k:cls")
    tr.add_argument("--unfreeze", nargs="*", default=None, metavar="BACKBONE",
                    help="fine-tune these image backbones end to end (none named: all); slow, no feature cache")
    tr.add_argument("--epochs", type=int, default=None, help="= --set train.epochs=N (default: the preset's)")
    tr.add_argument("--attention", choices=["cross", "self"], default=None,
                    help="= --set decoder.attention=...; 'self' is the paper's ablation (default: the preset's)")
    tr.add_argument("--backbone-lr", type=float, default=None,
                    help="= --set train.backbone_lr=...; learning rate of unfrozen backbones (default: the preset's)")
    tr.set_defaults(func=run)


def preset_args(q) -> None:
    # The names written out, not spom.presets.preset_names(): that module imports torch, and --help
    # stays torch-free. tests/test_presets.py checks the list against the preset files.
    q.add_argument("--preset", default="offline",
                   help="a built-in preset (offline, offline-new-camera, paper, paper-offline, dinov2-small-siglip, "
                        "uniter-base, uniter-large: README 'Presets') or a .toml file "
                        "(default: %(default)s)")
    q.add_argument("--set", dest="settings", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="change one config field, e.g. --set decoder.d_model=256 --set train.lr=1e-4 (repeatable)")


def chosen_preset(a):
    """--preset, then ablations, then --unfreeze, then --set and its alias flags, in that order."""
    from spom.presets import ablate, apply_settings, get_preset

    preset = get_preset(a.preset)
    if a.slots is not None or a.sr is not None:
        preset = ablate(preset, split_csv(a.slots), split_csv(a.sr))
    if a.backbone_lr is not None and a.unfreeze is None:
        raise SpomError("--backbone-lr: only with --unfreeze (frozen backbones are not trained)")
    if a.unfreeze is not None:  # named backbones, or every image backbone of the representation
        names = a.unfreeze or preset.representation.image_backbones()
        if not names:
            raise SpomError("--unfreeze: this representation has no image backbone")
        preset = dataclasses.replace(preset, train=dataclasses.replace(preset.train, unfreeze=list(names)))
    for flag, field in ALIASES.items():  # typed by argparse already: no TOML to read
        value = getattr(a, flag)
        if value is not None:
            section, _, name = field.partition(".")
            preset = preset.with_values(section, {name: value}, f"--{flag.replace('_', '-')}")
    return apply_settings(preset, a.settings)


def run(a) -> None:
    from spom.device import resolve_device
    from spom.experiment import train_run
    from spom.metrics import format_mean_std

    if Path(a.out).exists() and not Path(a.out).is_dir():
        raise SpomError(f"--out {a.out}: is a file; give a run folder")
    refuse_overwriting_inputs({"--out": [a.out]}, [a.data])  # a run is never written into its dataset
    preset = chosen_preset(a)
    device = resolve_device(a.device)  # a missing device is an error before any work
    ds = read_data(a)
    summary = train_run(ds, a.out, preset, seeds=a.seeds, cache_dir=cache_dir(a), device=device,
                        precision=a.precision, log_to=a.log_to, features_in=a.features_in,
                        parallel_seeds=a.parallel_seeds)
    if not summary:  # a torchrun process other than the first: that one reports
        return
    m = next(iter(summary["models"].values()))  # the run's model (the preset's variant)
    line = f"valid accuracy {format_mean_std(m['valid_accuracy'])}"
    if "test_accuracy" in m:
        line += f", test accuracy {format_mean_std(m['test_accuracy'])} over seeds {a.seeds}"
    print(line)
    print(f"representations used: {json.dumps(summary['representations'])}")
    print(f"model: {m['name']}; decoder weights: {m['runs'][0]['decoder_weights']}")
    print(f"checkpoint: {Path(a.out) / 'checkpoint'} (seed {m['selected_seed']}, best validation)")
    if "ensemble" in m:  # two seeds or more: their mean P(success), one model
        e = m["ensemble"]
        print(f"ensemble: {e['checkpoint']} (seeds {e['seeds']}), validation accuracy {100 * e['valid_accuracy']:.2f}"
              + (f", test accuracy {100 * e['test_accuracy']:.2f}" if "test_accuracy" in e else ""))
