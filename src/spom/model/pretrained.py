"""A trained model saves itself and loads back, from a folder or the Hugging Face Hub.

A checkpoint is a folder in the Hugging Face convention:

    config.json        format + version, the preset (representation, decoder, train), the token
                       layout, backbone ids, dataset fingerprint, calibration, metrics
    model.safetensors  the weights (with fine-tuned backbones, theirs too)
    README.md          the model card, generated: representations, data, metrics, licence

It alone rebuilds the model. Format 1 (spom 0.1.0 before the token layout was stored) still
loads: its layout is read from the shapes it recorded, in their order.
"""

from __future__ import annotations

import dataclasses
import math
import re
import shutil
import tempfile
from pathlib import Path

import torch
import torch.nn as nn
from safetensors.torch import load_file, save

from spom.atomic import json_text, replace_dir, writing
from spom.data.io import read_json
from spom.errors import SpomError, require
from spom.representation.config import RepresentationConfig
from spom.representation.layout import TokenLayout
from spom.version import __version__

FORMAT = "spom-checkpoint"
FORMAT_VERSION = 2  # 2: the token layout is stored; 1: only the shapes; 3: a seed ensemble (model/ensemble.py)
READABLE = (1, 2, 3)
DEFAULT_DESCRIPTION = "Contrastive λ-Repformer (Goko, Kambara et al., CoRL 2024)"  # checkpoints that say none
_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


class PretrainedModel(nn.Module):
    """save_pretrained / from_pretrained / push_to_hub for a model with `cfg` and `layout`.
    `config` holds what the checkpoint recorded (preset, calibration, metrics, ...)."""

    config_class: type  # the decoder config dataclass, set by the subclass
    format_version = FORMAT_VERSION  # what save_pretrained writes
    description = DEFAULT_DESCRIPTION  # what the model is, in words (the model card)
    config: dict = {}
    checkpoint: str | None = None  # the folder it was loaded from: it named the backbones, not the user

    def save_pretrained(self, folder, preset: dict, meta: dict) -> Path:
        """Write the checkpoint folder atomically (temp folder, then rename). preset: the
        Preset's dict; meta: backbones, dataset, temperature, threshold, metrics, history."""
        folder = Path(folder)
        rep = RepresentationConfig(**preset["representation"])
        config = {"format": FORMAT, "format_version": self.format_version, "spom_version": __version__,
                  "model": self.description, "preset": preset, "layout": self.layout.to_dict(),
                  "representations": rep.used(self.layout.fine_tuned), **meta}
        text = json_text(config, folder / "config.json")
        # on the CPU: a checkpoint loads on any device; as bytes, so a full disk is an OSError
        weights = save({k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()})
        tmp = folder.with_name(f".{folder.name}.tmp")  # one name: what a kill left is removed here next time
        try:
            with writing(folder):
                if tmp.exists():
                    shutil.rmtree(tmp)
                tmp.mkdir(parents=True)
                (tmp / "model.safetensors").write_bytes(weights)
                (tmp / "config.json").write_text(text, encoding="utf-8")
                (tmp / "README.md").write_text(model_card(config), encoding="utf-8")
                replace_dir(tmp, folder)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.config = config
        return folder

    @classmethod
    def from_pretrained(cls, path, device="cpu"):
        """A checkpoint folder, a file in it, a run folder holding `checkpoint/`, or a Hub repo
        id; the model on `device` (auto, cpu, cuda, cuda:N, mps). The config is checked against
        the weights' shapes before the model is built: a config from someone else may ask for a
        million layers or a width of 2**63."""
        from spom.device import resolve_device

        device = resolve_device(device)
        folder = resolve(path)
        config = read_config(folder)
        weights = folder / "model.safetensors"
        if not weights.is_file():
            raise SpomError(f"{weights}: missing checkpoint file")
        where = folder / "config.json"
        v1 = config["format_version"] == 1
        try:
            preset = config.get("preset")
            require(isinstance(preset, dict), "preset", "must be an object", preset)
            for section in ("decoder", "representation", *(("train",) if v1 else ())):
                require(isinstance(preset.get(section), dict), f"preset.{section}", "must be an object",
                        preset.get(section))
            decoder = cls.config_class.from_saved(preset["decoder"])
            rep = RepresentationConfig(**preset["representation"])
            if v1:  # fine-tuning was a training option then
                tuned = list(preset["train"].get("unfreeze", []))
                layout = TokenLayout.from_shapes(config["image_shapes"], config["text_shapes"], rep, tuned)
            else:
                layout = TokenLayout.from_dict(config["layout"])
        except (KeyError, TypeError) as e:
            raise SpomError(f"{where}: incomplete checkpoint config (field {e})") from None
        except SpomError as e:
            raise SpomError(f"{where}: {e}") from None
        shapes = _weight_shapes(weights, strip_decoder=v1 and bool(layout.fine_tuned))
        _check_layer_counts(decoder, shapes, where, weights)
        from spom.backbones import create_backbone
        from spom.backbones.registry import named_by_checkpoint

        with named_by_checkpoint(folder):
            backbones = {n: create_backbone(n) for n in layout.fine_tuned}
        try:
            with torch.device("meta"):  # shapes only: nothing is allocated
                planned = cls.build(decoder, layout, backbones, config)
        except SpomError as e:
            raise SpomError(f"{where}: {e}") from None
        except Exception as e:  # torch refuses sizes beyond int64 in several types
            raise SpomError(f"{where}: describes a model torch cannot build ({type(e).__name__}: "
                            f"{_first_line(e)})") from None
        want = {k: tuple(v.shape) for k, v in planned.state_dict().items()}
        if want != shapes:
            raise SpomError(f"{weights}: weights do not match the checkpoint config ({_difference(want, shapes)})")
        model = cls.build(decoder, layout, backbones, config)
        try:
            state = load_file(str(weights))
            if v1 and layout.fine_tuned:  # was FineTuned(decoder, nets)
                state = {_strip_decoder(k): v for k, v in state.items()}
            model.load_state_dict(state)
        except Exception as e:  # safetensors and torch raise several types for bad files
            raise SpomError(f"{weights}: weights do not match the checkpoint config ({_first_line(e)})") from None
        model.config = config
        model.checkpoint = str(folder)
        return model.to(device).eval()

    @classmethod
    def build(cls, decoder, layout: TokenLayout, backbones: dict, config: dict) -> "PretrainedModel":
        """The model a checkpoint's config describes, with fresh weights."""
        if "ensemble" in config:
            raise SpomError("holds a seed ensemble: load it with spom.load (spom.model.ensemble.load_model)")
        return cls(decoder, layout, backbones)

    def push_to_hub(self, repo_id: str, private: bool = False, token: str | None = None) -> str:
        """Upload this model (saved as a checkpoint folder, with its card) to the Hub."""
        with tempfile.TemporaryDirectory() as tmp:
            folder = self.save_pretrained(Path(tmp) / "checkpoint", self.config["preset"],
                                          {k: v for k, v in self.config.items() if k not in _WRITTEN})
            return push_folder(folder, repo_id, private, token)


_WRITTEN = ("format", "format_version", "spom_version", "model", "preset", "layout", "representations")


def _first_line(e: Exception) -> str:
    return (str(e).splitlines() or [""])[0]


def _strip_decoder(key: str) -> str:
    return key[len("decoder."):] if key.startswith("decoder.") else key


def _weight_shapes(weights: Path, strip_decoder: bool) -> dict[str, tuple]:
    """Each tensor's shape from the safetensors header (the tensors themselves are not read)."""
    from safetensors import safe_open

    try:
        with safe_open(str(weights), "pt") as f:
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as e:  # safetensors raises several types for a bad header
        raise SpomError(f"{weights}: not a readable safetensors file ({_first_line(e)})") from None
    return {_strip_decoder(k) if strip_decoder else k: v for k, v in shapes.items()}


_LAYER = re.compile(r"\.layers\.(\d+)\.")  # torch's stacks: encoder.layers.0.self_attn...


def _check_layer_counts(decoder, shapes: dict, where: Path, weights: Path) -> None:
    """The decoder config's layer counts (its *_layers fields) within the deepest layer stack of
    the weights: building the model even without memory takes time per layer."""
    deepest = max((int(m.group(1)) + 1 for k in shapes for m in [_LAYER.search(k)] if m), default=0)
    for f in dataclasses.fields(decoder):
        n = getattr(decoder, f.name)
        if f.name.endswith("_layers") and n > deepest:
            raise SpomError(f"{where}: field 'decoder.{f.name}' is {n}, but {weights.name} holds "
                            f"{deepest} layers at most")


def _difference(want: dict, have: dict) -> str:
    missing, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
    if missing:
        return f"{len(missing)} tensor(s) missing, e.g. {missing[0]}"
    if extra:
        return f"{len(extra)} unexpected tensor(s), e.g. {extra[0]}"
    k = next(k for k in sorted(want) if want[k] != have[k])
    return f"{k} has shape {list(have[k])}, the config gives {list(want[k])}"


def read_config(folder: Path) -> dict:
    path = folder / "config.json"
    if not path.is_file():
        raise SpomError(f"{path}: missing checkpoint file")
    config = read_json(path)
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise SpomError(f"{path}: not a spom checkpoint (no format '{FORMAT}')")
    if config.get("format_version") not in READABLE:
        raise SpomError(f"{path}: checkpoint format version {config.get('format_version')} "
                        f"(written by spom {config.get('spom_version')}); this spom "
                        f"{__version__} reads versions {', '.join(map(str, READABLE))}")
    try:
        check_calibration(config)
    except SpomError as e:
        raise SpomError(f"{path}: {e}") from None
    return config


def check_calibration(config: dict) -> None:
    """The numbers a prediction is made from, checked once at load: a temperature of 0 would give
    NaN, a negative one invert every probability, a threshold of 5 never say success."""
    t = config.get("temperature", 1.0)
    require(_finite(t) and t > 0, "temperature", "must be a finite number above 0", t)
    if "threshold" in config:  # format 1
        require(_probability(config["threshold"]), "threshold", "must be a number in [0, 1]", config["threshold"])
    confirm = config.get("stream_confirm")
    require(confirm is None or (isinstance(confirm, int) and not isinstance(confirm, bool) and confirm >= 1),
            "stream_confirm", "must be an integer of at least 1", confirm)
    points = config.get("operating_points", {})
    require(isinstance(points, dict), "operating_points", "must be a table of operating points", points)
    for name, pt in points.items():
        require(isinstance(pt, dict), f"operating_points.{name}", "must be a table", pt)
        if "unavailable" in pt:
            continue
        for key in ("threshold", "failure_at_most", "target"):
            if key == "threshold" or pt.get(key) is not None:
                require(_probability(pt.get(key)), f"operating_points.{name}.{key}", "must be a number in [0, 1]",
                        pt.get(key))
    v = config.get("validation")
    if v is None:  # made before spom 0.3
        return
    require(isinstance(v, dict) and isinstance(v.get("p_success"), list) and isinstance(v.get("label"), list),
            "validation", "must hold the lists 'p_success' and 'label'", v)
    for p in v["p_success"]:
        require(_probability(p), "validation.p_success", "must hold numbers in [0, 1]", p)
    for y in v["label"]:
        require(isinstance(y, bool), "validation.label", "must hold true / false", y)
    require(len(v["p_success"]) == len(v["label"]), "validation",
            f"must hold as many labels as scores ({len(v['p_success'])})", len(v["label"]))


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _probability(x) -> bool:
    return _finite(x) and 0.0 <= x <= 1.0


def resolve(path) -> Path:
    """The checkpoint folder for a folder, a file inside it, a run folder holding `checkpoint/`,
    or a Hugging Face Hub repo id ("user/repo", through the hub cache; HF_HUB_OFFLINE honoured)."""
    p = Path(path)
    if p.is_file():
        p = p.parent
    if (p / "checkpoint").is_dir() and not (p / "config.json").exists():
        p = p / "checkpoint"
    if p.exists():
        return p
    if _REPO_ID.match(str(path)):
        return _download(str(path))
    raise SpomError(f"{path}: checkpoint not found")


def _download(repo_id: str) -> Path:
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError, RepositoryNotFoundError

    try:
        return Path(snapshot_download(repo_id, allow_patterns=["config.json", "model.safetensors", "README.md"]))
    except LocalEntryNotFoundError:
        raise SpomError(f"{repo_id}: checkpoint not found (no such folder, and not in the Hugging Face "
                        "cache while offline)") from None
    except RepositoryNotFoundError:
        raise SpomError(f"{repo_id}: checkpoint not found (no such folder or Hugging Face repo)") from None
    except (HfHubHTTPError, OSError) as e:
        raise SpomError(f"{repo_id}: could not be downloaded ({str(e).splitlines()[0]})") from None


def push_folder(folder, repo_id: str, private: bool = False, token: str | None = None) -> str:
    """Upload a checkpoint folder to the Hub (model card written first if missing); returns
    the commit URL."""
    from huggingface_hub import HfApi
    from huggingface_hub.errors import HfHubHTTPError

    folder = resolve(folder)
    config = read_config(folder)
    if not _REPO_ID.match(repo_id):
        raise SpomError(f"--repo {repo_id!r}: expected a Hugging Face repo id 'user/name'")
    with tempfile.TemporaryDirectory() as tmp:
        staged = Path(tmp) / "checkpoint"
        shutil.copytree(folder, staged)
        if not (staged / "README.md").exists():  # a format-1 checkpoint has no card
            (staged / "README.md").write_text(model_card(config), encoding="utf-8")
        api = HfApi(token=token)
        try:
            api.create_repo(repo_id, private=private, exist_ok=True)
            info = api.upload_folder(repo_id=repo_id, folder_path=staged,
                                     commit_message=f"spom {config.get('spom_version')} checkpoint")
        except (HfHubHTTPError, OSError) as e:
            raise SpomError(f"{repo_id}: upload failed ({str(e).splitlines()[0]})") from None
    return str(getattr(info, "commit_url", info))


def model_card(config: dict) -> str:
    """The README.md of a checkpoint: Hub metadata, what it reads, what it was trained and
    measured on."""
    used = config.get("representations", {})
    metrics = config.get("metrics", {})
    test = metrics.get("test", {})
    lines = ["---", "library_name: spom", "license: mit",
             "tags:", "- robotics", "- success-detection", "- lambda-repformer", "---", "",
             f"# spom success detector ({config['preset']['name']})", "",
             "Predicts P(success) of a robot manipulation from an instruction and an image before "
             f"and after it: {config.get('model', DEFAULT_DESCRIPTION)}, trained with spom {config.get('spom_version')}"
             + (f"; decoder weights: {metrics['decoder_weights']}" if "decoder_weights" in metrics else "") + ".", "",
             "```python", "import spom", "", 'model = spom.load("<this repo id or folder>")',
             'p = model.predict("open the drawer", "before.jpg", "after.jpg")', "```", "",
             "## Representations", "", "| slot | sources |", "|---|---|"]
    for slot in ("SR", "AR", "NR", "language", "narrator", "fine_tuned"):
        if slot in used:
            value = used[slot]
            lines.append(f"| {slot} | {', '.join(value) if isinstance(value, list) else value or 'none'} |")
    lines += ["", "Backbones (weights + preprocessing): "
              + ", ".join(f"`{v}`" for v in config.get("backbones", {}).values()), ""]
    dataset = config.get("dataset", {})
    if dataset:
        trained = (f"seeds {metrics.get('seeds')}, validation accuracy {_num(metrics.get('valid_accuracy'))}"
                   if "ensemble" in config else
                   f"seed {metrics.get('seed', '?')}, best validation accuracy {_num(metrics.get('valid_accuracy'))} "
                   f"at epoch {metrics.get('best_epoch', '?')}")
        lines += ["## Training data", "", f"`{Path(dataset.get('root', '?')).name}` "
                  f"(fingerprint `{dataset.get('fingerprint', '?')}`), {trained}.", ""]
    if test:
        lines += ["## Evaluation (test split)", "", "| metric | value |", "|---|---|"]
        lines += [f"| {k} | {_num(test.get(k))} |" for k in ("accuracy", "balanced_accuracy", "f1", "auroc",
                                                             "ece", "brier", "n") if k in test]
        lines.append("")
    lines += [f"Calibration: temperature {_num(config.get('temperature'))}.", ""]
    points = config.get("operating_points") or {}
    if points:
        lines += ["## Operating points (chosen on validation)", "",
                  "`spom.load(folder, operating_point=NAME)`; `conformal:A` answers unsure between its "
                  "two bounds.", "",
                  "| name | success when P(success) >= | failure when P <= | target |", "|---|---|---|---|"]
        lines += [f"| {name} | {_num(pt.get('threshold'))} | {_num(pt.get('failure_at_most'))} | "
                  f"{_num(pt.get('target'))} |" if "unavailable" not in pt else f"| {name} | unavailable | | |"
                  for name, pt in points.items()]
        lines.append("")
    if config.get("stream_confirm") is not None:
        lines += [f"Streams: the alarm fires after {config['stream_confirm']} consecutive frames at or above "
                  "the threshold (chosen on validation videos).", ""]
    lines += ["## Licence", "", "The spom code is MIT-licensed. These weights were trained on features "
              "of the backbones above, which carry their own licences.", ""]
    return "\n".join(lines)


def _num(v) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v if v is not None else "n/a")
