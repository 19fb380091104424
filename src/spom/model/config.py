"""Config dataclasses for the decoder and its training, the named presets, preset files (TOML)
and the slot ablations.

Every checkpoint stores these, so a checkpoint alone rebuilds the model.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path

from spom.encoders.representation import SLOTS, RepresentationConfig, split_source
from spom.errors import SpomError

VARIANTS = ("contrastive", "after_only", "instruction_only")
ATTENTIONS = ("cross", "self")


@dataclass
class DecoderConfig:
    # contrastive: the λ-Repformer (before→after, then language→difference).
    # after_only / instruction_only: sanity models that see less (same code, stages skipped).
    variant: str = "contrastive"
    d_model: int = 512
    n_heads: int = 8
    enc_layers: int = 4
    dec_layers: int = 4
    ff: int = 2048
    dropout: float = 0.4
    head_hidden: int = 128
    # A learned embedding per source token (type + grid position). The public code has none;
    # without it the pooled grid is an unordered set of patches.
    token_embeddings: bool = False
    # Stage 1's target is λ(after) + Linear(λ(after) − λ(before)) instead of λ(after) alone: an
    # explicit per-token change signal (grid tokens are aligned, the camera is fixed). The public
    # code has none; on 840 training episodes the cross-attention alone does not find it reliably.
    explicit_difference: bool = False
    # "cross": each stage an encoder-decoder Transformer (the public code). "self": the paper's
    # attention ablation, self-attention over [src; tgt] at the same parameter budget (repformer.py).
    attention: str = "cross"


@dataclass
class TrainConfig:
    epochs: int = 150
    batch_size: int = 32
    optimizer: str = "adam"  # "adam": coupled L2 as in the public code; "adamw": decoupled
    lr: float = 1e-6
    weight_decay: float = 0.1
    # Fraction of each batch's successes re-paired with another task's instruction (nearest in
    # language space, so antonyms first) and labelled failure, as SP-RT-1 built its negatives.
    swap_augment: float = 0.0
    seed: int = 0
    # Image backbones fine-tuned end to end with the decoder (the paper's unfrozen table; no
    # feature cache for them, finetune.py), at their own small learning rate.
    unfreeze: list[str] = field(default_factory=list)
    backbone_lr: float = 1e-5


@dataclass
class Preset:
    name: str
    representation: RepresentationConfig = field(default_factory=RepresentationConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "Preset":
        def make(cls, values):
            names = {f.name for f in fields(cls)}
            unknown = set(values) - names
            if unknown:
                raise SpomError(f"config field(s) {sorted(unknown)} unknown to {cls.__name__}")
            return cls(**values)

        return Preset(d["name"], make(RepresentationConfig, d["representation"]),
                      make(DecoderConfig, d["decoder"]), make(TrainConfig, d["train"]))


def paper_preset() -> Preset:
    """The published configuration (DESIGN.md §1), from presets/paper.toml: ViT, DINOv2 and CLIP
    RN101 layer3 grid (196 tokens) as SR, CLIP RN101 pooled as AR, the public code's decoder and
    optimiser. Needs the paper's weights (hub cache or local folders)."""
    return load_preset_file(_builtin_files()["paper"])


def paper_offline_preset() -> Preset:
    """The public code's decoder and optimiser on the offline backbones (196 grid tokens, d 512,
    4+4 layers, 150 epochs): the paper's decoder cost, runnable with only PyPI weights."""
    return Preset("paper-offline", RepresentationConfig(grid_pool=1), DecoderConfig(), TrainConfig())


def offline_preset() -> Preset:
    """Sized so the demo trains in minutes on 2 CPU cores: 7×7 grid (50 tokens an image),
    d 128, one encoder and one decoder layer per stage, AdamW at 3e-4 for 30 epochs."""
    return Preset(
        "offline",
        RepresentationConfig(grid_pool=2),
        DecoderConfig(d_model=128, n_heads=4, enc_layers=1, dec_layers=1, ff=256, dropout=0.1,
                      token_embeddings=True, explicit_difference=True),
        TrainConfig(epochs=30, batch_size=32, optimizer="adamw", lr=3e-4, weight_decay=0.01,
                    swap_augment=0.25),
    )


PRESETS = {"offline": offline_preset, "paper-offline": paper_offline_preset}


def _builtin_files() -> dict:
    """The preset files shipped in spom/presets/, by name (file stem)."""
    folder = resources.files("spom") / "presets"
    return {Path(f.name).stem: f for f in sorted(folder.iterdir(), key=lambda f: f.name) if f.name.endswith(".toml")}


def preset_names() -> list[str]:
    files = _builtin_files()
    return ["offline", "paper"] + [n for n in list(PRESETS) + list(files) if n not in ("offline", "paper")]


def get_preset(name: str) -> Preset:
    """A built-in preset by name, or a TOML preset file by path."""
    if name in PRESETS:
        return PRESETS[name]()
    files = _builtin_files()
    if name in files:
        return load_preset_file(files[name])
    if name.endswith(".toml") or Path(name).exists():
        return load_preset_file(Path(name))
    raise SpomError(f"unknown preset {name!r} (available: {', '.join(preset_names())}; or a path to a .toml file)")


# ---- preset files ------------------------------------------------------------------------------
# A preset file names any of: name, base (a built-in preset to start from, e.g. "paper"; default:
# the dataclass defaults, i.e. the public code's decoder and training), and tables [representation], [decoder],
# [train] with the fields of those dataclasses. See spom/presets/*.toml.

_SECTIONS = ("representation", "decoder", "train")


def load_preset_file(path) -> Preset:
    where = f"preset file {path}"
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SpomError(f"{where}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SpomError(f"{where}: cannot be read ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise SpomError(f"{where}: invalid TOML ({e})") from None
    unknown = sorted(set(data) - {"name", "base", *_SECTIONS})
    if unknown:
        raise SpomError(f"{where}: unknown field {unknown[0]!r} (known: name, base, {', '.join(_SECTIONS)})")
    base = data.get("base")
    if base is None:
        preset = Preset("custom")
    elif isinstance(base, str) and base in preset_names():
        preset = get_preset(base)
    else:
        raise SpomError(f"{where}: field 'base' must name a built-in preset ({', '.join(preset_names())}), "
                        f"got {base!r}")
    name = data.get("name", Path(path.name).stem)
    if not isinstance(name, str) or not name:
        raise SpomError(f"{where}: field 'name' must be a non-empty string")
    parts = {}
    for section in _SECTIONS:
        values = data.get(section, {})
        if not isinstance(values, dict):
            raise SpomError(f"{where}: {section!r} must be a table ([{section}])")
        current = getattr(preset, section)
        parts[section] = dataclasses.replace(current, **_checked(values, current, section, where))
    rep = parts["representation"]
    folder = Path(str(path)).parent
    rep = dataclasses.replace(rep, **{s: [_relative_to(src, folder) for src in getattr(rep, s)]
                                      for s in (*SLOTS, "language")})
    if parts["decoder"].variant not in VARIANTS:
        raise SpomError(f"{where}: field 'decoder.variant' must be one of {', '.join(VARIANTS)}")
    return Preset(name, rep, parts["decoder"], parts["train"])


def _checked(values: dict, current, section: str, where: str) -> dict:
    """values, each checked against the type of the field's current value."""
    known = {f.name for f in fields(current)}
    for key, v in values.items():
        field_name = f"{section}.{key}"
        if key not in known:
            raise SpomError(f"{where}: unknown field {field_name!r} (known: {', '.join(sorted(known))})")
        want = getattr(current, key)
        if isinstance(want, list):
            ok = isinstance(v, list) and all(isinstance(x, str) and _is_source(x) for x in v)
            what = 'a list of "<backbone>:<output>" strings'
        elif isinstance(want, bool):
            ok, what = isinstance(v, bool), "true or false"
        elif isinstance(want, int):
            ok, what = isinstance(v, int) and not isinstance(v, bool), "an integer"
        elif isinstance(want, float):
            ok, what = isinstance(v, (int, float)) and not isinstance(v, bool), "a number"
        else:
            ok, what = isinstance(v, str), "a string"
        if not ok:
            raise SpomError(f"{where}: field {field_name!r} must be {what} (got {v!r})")
    return {k: float(v) if isinstance(getattr(current, k), float) else v for k, v in values.items()}


def _is_source(s: str) -> bool:
    backbone, output = split_source(s)
    return bool(backbone) and bool(output)


def _relative_to(source: str, folder: Path) -> str:
    """A local path written "./…" or "../…" in a preset file is relative to that file."""
    backbone, output = split_source(source)
    prefix, sep, arg = backbone.partition(":")
    if sep and arg.startswith(("./", "../")):
        return f"{prefix}:{(folder / arg).resolve()}:{output}"
    return source


# ---- ablations ---------------------------------------------------------------------------------

def ablate(preset: Preset, slots: list[str] | None = None, sr: list[str] | None = None) -> Preset:
    """Keep only the given slots of SR / AR / NR and/or replace the SR sources (the paper's
    ablation tables); the preset's name records the change."""
    rep, tags = preset.representation, []
    if sr is not None:
        bad = [s for s in sr if not _is_source(s)]
        if bad or not sr:
            raise SpomError(f'--sr: give "<backbone>:<output>" sources separated by commas (got {",".join(sr)!r})')
        if slots is not None and "sr" not in slots:
            raise SpomError("--sr: the SR slot is not among --slots")
        rep, tags = dataclasses.replace(rep, sr=list(sr)), [f"sr={','.join(sr)}"]
    if slots is not None:
        unknown = [s for s in slots if s not in SLOTS]
        if unknown or not slots:
            raise SpomError(f"--slots: unknown slot {unknown[0] if unknown else ''!r} (choose from {', '.join(SLOTS)})")
        rep = dataclasses.replace(rep, **{s: [] for s in SLOTS if s not in slots})
        tags.insert(0, f"slots={','.join(slots)}")
    if not (rep.sr or rep.ar or rep.nr):
        raise SpomError(f"preset {preset.name!r}: no SR, AR or NR source left for the images")
    name = f"{preset.name}[{';'.join(tags)}]" if tags else preset.name
    return dataclasses.replace(preset, name=name, representation=rep)
