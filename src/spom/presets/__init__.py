"""Presets: a name + the three configs (representation, decoder, training), saved in every checkpoint.

Every built-in preset is a TOML file beside this module (offline.toml, paper.toml, ...); a
user's preset is a TOML file too. The schema is the config dataclasses, each of which checks
its own values (`__post_init__`). A file names any of: `name`, `base` (a built-in preset to
start from; default "offline", the embedded default) and tables [representation], [decoder],
[train] with fields of RepresentationConfig, DecoderConfig, TrainConfig. On the command line,
`--set section.field=value` changes one field (a TOML value; bare words are strings).
"""

from __future__ import annotations

import dataclasses
import json
try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10 (ROS 2 Humble): tomli is the same parser
    import tomli as tomllib
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path

from spom.errors import SpomError
from spom.model.repformer import DecoderConfig
from spom.representation.config import SLOTS, RepresentationConfig, is_source, split_source
from spom.train import TrainConfig

DEFAULT = "offline"
SECTIONS = {"representation": RepresentationConfig, "decoder": DecoderConfig, "train": TrainConfig}


@dataclass
class Preset:
    name: str = DEFAULT
    representation: RepresentationConfig = field(default_factory=RepresentationConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "Preset":
        """A checkpoint's preset: every section, fields known to this version."""
        parts = {}
        for section, cls in SECTIONS.items():
            values = d[section]
            if not isinstance(values, dict):
                raise SpomError(f"config field 'preset.{section}' must be an object (got {type(values).__name__})")
            unknown = set(values) - {f.name for f in fields(cls)}
            if unknown:
                raise SpomError(f"config field(s) {sorted(unknown)} unknown to {cls.__name__}")
            parts[section] = cls.from_saved(values) if hasattr(cls, "from_saved") else cls(**values)
        return Preset(d["name"], **parts)

    def to_toml(self) -> str:
        """This preset as a preset file (every field written out: base = "offline" is overridden)."""
        lines = [f"name = {_toml(self.name)}", 'base = "offline"']
        for section in SECTIONS:
            lines += ["", f"[{section}]"]
            lines += [f"{k} = {_toml(v)}" for k, v in asdict(getattr(self, section)).items() if v is not None]
        return "\n".join(lines) + "\n"

    def with_values(self, section: str, values: dict, where: str) -> "Preset":
        """This preset with fields of one section replaced, each type-checked (one-line errors
        naming `where` and the field), then range-checked by the dataclass."""
        current = getattr(self, section)
        try:
            new = dataclasses.replace(current, **_checked(values, current, section))
        except SpomError as e:
            raise SpomError(f"{where}: {e}") from None
        return dataclasses.replace(self, **{section: new})


def _builtin_files() -> dict:
    """The preset files shipped beside this module, by name (file stem)."""
    folder = resources.files("spom") / "presets"
    return {Path(f.name).stem: f for f in sorted(folder.iterdir(), key=lambda f: f.name) if f.name.endswith(".toml")}


def preset_names() -> list[str]:
    names = list(_builtin_files())
    return ["offline", "paper"] + [n for n in names if n not in ("offline", "paper")]


def get_preset(name: str) -> Preset:
    """A built-in preset by name, or a TOML preset file by path."""
    files = _builtin_files()
    if name in files:
        return load_preset_file(files[name])
    if name.endswith(".toml") or _exists(name):
        return load_preset_file(Path(name))
    raise SpomError(f"unknown preset {name!r} (available: {', '.join(preset_names())}; or a path to a .toml file)")


def _exists(name: str) -> bool:
    try:
        return Path(name).exists()
    except OSError:  # a name the file system cannot hold (too long): no such file
        return False


def _parse_toml(text: str) -> dict:
    """tomllib.loads; TOML that Python cannot hold is a SpomError (the caller names the input),
    TOML that is not TOML raises TOMLDecodeError as before."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        raise
    except ValueError as e:  # an integer of more than 4,300 digits (int()'s limit)
        raise SpomError(f"invalid TOML ({str(e).partition(';')[0]})") from None
    except RecursionError:
        raise SpomError("invalid TOML (arrays or inline tables nested too deeply)") from None


def load_preset_file(path) -> Preset:
    where = f"preset file {path}"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpomError(f"{where}: no such file") from None
    except (OSError, ValueError) as e:  # ValueError: not UTF-8, or a NUL in the file name
        raise SpomError(f"{where}: cannot be read ({e})") from None
    try:
        data = _parse_toml(text)
    except tomllib.TOMLDecodeError as e:
        raise SpomError(f"{where}: invalid TOML ({e})") from None
    except SpomError as e:
        raise SpomError(f"{where}: {e}") from None
    unknown = sorted(set(data) - {"name", "base", *SECTIONS})
    if unknown:
        raise SpomError(f"{where}: unknown field {unknown[0]!r} (known: name, base, {', '.join(SECTIONS)})")
    base = data.get("base", DEFAULT)
    stem = Path(path.name).stem
    if base == stem == DEFAULT:  # offline.toml itself: the dataclass defaults
        preset = Preset()
    elif isinstance(base, str) and base in preset_names() and base != stem:
        preset = get_preset(base)
    else:
        raise SpomError(f"{where}: field 'base' must name a built-in preset ({', '.join(preset_names())}), "
                        f"got {base!r}")
    name = data.get("name", stem)
    if not isinstance(name, str) or not name:
        raise SpomError(f"{where}: field 'name' must be a non-empty string")
    for section in SECTIONS:
        values = data.get(section, {})
        if not isinstance(values, dict):
            raise SpomError(f"{where}: {section!r} must be a table ([{section}])")
        if section == "representation":  # "./…" paths are relative to the file
            folder = Path(str(path)).parent
            values = {k: [_relative_to(s, folder) for s in v] if k in (*SLOTS, "language") and _sources(v) else v
                      for k, v in values.items()}
        preset = preset.with_values(section, values, where)
    return dataclasses.replace(preset, name=name)


def apply_settings(preset: Preset, settings: list[str]) -> Preset:
    """`--set section.field=value` overrides, in order (a later one of a field wins). The value is
    read as TOML (1e-4, true, ["a:b"], "text"); a bare word that is not TOML is a string (--set
    decoder.attention=self). A section's fields change together, so checks between fields
    (n_heads divides d_model) see all of them."""
    changes: dict[str, dict] = {}
    for item in settings:
        key, sep, text = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise SpomError(f"--set {item!r}: expected section.field=value (e.g. train.epochs=50)")
        if section not in SECTIONS:
            raise SpomError(f"--set {item!r}: unknown section {section!r} (known: {', '.join(SECTIONS)})")
        try:
            value = _parse_toml(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        except SpomError as e:
            raise SpomError(f"--set {item!r}: {e}") from None
        changes.setdefault(section, {})[name] = value
    for section, values in changes.items():
        preset = preset.with_values(section, values, "--set")
    return preset


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return json.dumps(v, ensure_ascii=False)  # a TOML basic string is a JSON string


def _sources(v) -> bool:
    return isinstance(v, list) and all(isinstance(s, str) for s in v)


def _checked(values: dict, current, section: str) -> dict:
    """values, each checked against the type of the field's current value (SpomError naming
    the field); integers given for float fields become floats."""
    known = {f.name for f in fields(current)}
    for key, v in values.items():
        field_name = f"{section}.{key}"
        if key not in known:
            raise SpomError(f"unknown field {field_name!r} (known: {', '.join(sorted(known))})")
        want = getattr(current, key)  # (what a value means is the dataclass's own check)
        if isinstance(want, list):
            ok, what = isinstance(v, list) and all(isinstance(x, str) for x in v), "a list of strings"
        elif isinstance(want, bool):
            ok, what = isinstance(v, bool), "true or false"
        elif isinstance(want, int):
            ok, what = isinstance(v, int) and not isinstance(v, bool), "an integer"
        elif isinstance(want, float):
            ok, what = isinstance(v, (int, float)) and not isinstance(v, bool), "a number"
        elif key == "narrator":
            ok, what = v is None or isinstance(v, str), "a narrator name"
        else:
            ok, what = isinstance(v, str), "a string"
        if not ok:
            raise SpomError(f"field {field_name!r} must be {what} (got {v!r})")
    return {k: float(v) if isinstance(getattr(current, k), float) else v for k, v in values.items()}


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
        bad = [s for s in sr if not is_source(s)]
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
