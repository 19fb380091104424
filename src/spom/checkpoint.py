"""A checkpoint is a folder: config.json (every config, backbone ids, dataset fingerprint,
calibration) + model.safetensors (weights; with fine-tuned backbones, theirs too). It alone
rebuilds the model."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

from safetensors.torch import load_file, save_file

import spom
from spom.atomic import atomic_write_json, replace_dir
from spom.backbones import create_backbone
from spom.errors import SpomError
from spom.finetune import FineTuned, representations
from spom.model.config import Preset
from spom.model.repformer import LambdaRepformer

FORMAT = "spom-checkpoint"
FORMAT_VERSION = 1


def save_checkpoint(folder, model: LambdaRepformer | FineTuned, preset: Preset, meta: dict) -> Path:
    """meta: image_shapes, text_shapes, backbones, dataset, temperature, threshold, metrics."""
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}."))
    config = {"format": FORMAT, "format_version": FORMAT_VERSION, "spom_version": spom.__version__,
              "preset": preset.to_dict(), "representations": representations(preset), **meta}
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp / "model.safetensors"))
    atomic_write_json(tmp / "config.json", config)
    replace_dir(tmp, folder)
    return folder


def resolve(path) -> Path:
    """Accept the checkpoint folder, a file inside it, or a run folder holding `checkpoint/`."""
    p = Path(path)
    if p.is_file():
        p = p.parent
    if (p / "checkpoint").is_dir() and not (p / "config.json").exists():
        p = p / "checkpoint"
    if not p.exists():
        raise SpomError(f"{path}: checkpoint not found")
    return p


def load_checkpoint(path) -> tuple[LambdaRepformer | FineTuned, Preset, dict]:
    folder = resolve(path)
    cfg_path, weights = folder / "config.json", folder / "model.safetensors"
    for f in (cfg_path, weights):
        if not f.is_file():
            raise SpomError(f"{f}: missing checkpoint file")
    try:
        config = json.loads(cfg_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SpomError(f"{cfg_path}: not valid JSON ({e})") from None
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise SpomError(f"{cfg_path}: not a spom checkpoint (no format '{FORMAT}')")
    if config.get("format_version") != FORMAT_VERSION:
        raise SpomError(f"{cfg_path}: checkpoint format version {config.get('format_version')} "
                        f"(written by spom {config.get('spom_version')}); this spom "
                        f"{spom.__version__} reads version {FORMAT_VERSION}")
    try:
        preset = Preset.from_dict(config["preset"])
        shapes = {k: {s: tuple(v) for s, v in config[k].items()} for k in ("image_shapes", "text_shapes")}
    except (KeyError, TypeError) as e:
        raise SpomError(f"{cfg_path}: incomplete checkpoint config (field {e})") from None
    model = LambdaRepformer(preset.decoder, shapes["image_shapes"], shapes["text_shapes"])
    if preset.train.unfreeze:  # fine-tuned backbones: their weights are in model.safetensors too
        model = FineTuned(model, preset.representation, {n: create_backbone(n) for n in preset.train.unfreeze})
    try:
        state = load_file(str(weights))
        model.load_state_dict(state)
    except Exception as e:  # safetensors and torch raise several types for bad files
        raise SpomError(f"{weights}: weights do not match the checkpoint config ({str(e).splitlines()[0]})") from None
    return model.eval(), preset, config


def copy_checkpoint(src, dst) -> None:
    dst = Path(dst)
    tmp = dst.with_name(f".{dst.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(src, tmp)
    replace_dir(tmp, dst)
