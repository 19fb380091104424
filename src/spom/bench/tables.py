"""Bench tables: rows to run over seeds, from a TOML file or built in (docs/bench.md).

A row is a model (a preset, then ablation overrides: model, slots, sr, unfreeze, `set` overrides,
variant) or a baseline (majority, xiao, judge:<backend spec> with style / shots / base_url).
The built-in tables are data (BUILTIN) in the same shape a TOML file has, except sr-backbones,
whose rows are the preset's own SR sources."""

from __future__ import annotations

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: tomli is the same parser
    import tomli as tomllib
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from spom.errors import SpomError
from spom.model.repformer import VARIANTS

BASELINES = ("majority", "xiao")
MODEL_KEYS = {"name", "preset", "model", "variant", "slots", "sr", "set", "unfreeze"}
JUDGE_KEYS = {"name", "baseline", "style", "shots", "base_url", "api_key_env"}
TABLE_KEYS = {"name", "title", "preset", "row"}


@dataclass(frozen=True)
class Row:
    name: str
    baseline: str | None = None  # None: a model row
    preset: str | None = None  # model rows: None = the table's, else --preset
    model: str | None = None  # a preset whose [decoder] and [train] the row takes (representation: the preset's)
    variant: str | None = None  # None: the decoder's own
    slots: list[str] | None = None
    sr: list[str] | None = None
    set: list[str] = field(default_factory=list)
    unfreeze: list[str] | None = None  # [] = every image backbone
    style: str | None = None  # judge rows
    shots: int = 0
    base_url: str | None = None
    api_key_env: str | None = None

    @property
    def kind(self) -> str:
        if self.baseline is None:
            return "model"
        return "judge" if self.baseline.startswith("judge:") else self.baseline

    @property
    def slug(self) -> str:
        """The row's folder name under OUT/cells/: its name, filesystem-safe."""
        return re.sub(r"[^A-Za-z0-9._-]+", "-", self.name).strip("-") or "row"

    def spec(self) -> dict:
        """What the row's results depend on (besides the dataset, seed and preset): a cell made
        under another spec is run again."""
        return {k: v for k, v in asdict(self).items() if v not in (None, [], 0)}


@dataclass(frozen=True)
class Table:
    name: str
    rows: list[Row]
    title: str = ""
    preset: str | None = None
    source: str = ""  # "table file X.toml" or "built-in table 'slots'": where errors point


BUILTIN = {
    "baselines": {
        "title": "Comparison with baselines (the paper's Table 1)",
        "row": [
            {"name": "λ-Repformer", "variant": "contrastive"},
            {"name": "instruction+after", "variant": "after_only"},
            {"name": "instruction only", "variant": "instruction_only"},
            {"name": "majority class", "baseline": "majority"},
            {"name": "Xiao et al. style", "baseline": "xiao"},
            {"name": "UNITER-style, 4 layers", "variant": "single_stream", "set": ["decoder.enc_layers=4"]},
            {"name": "UNITER-style base", "model": "uniter-base"},
            {"name": "UNITER-style large", "model": "uniter-large"},
            {"name": "GPT-4V style zero-shot", "baseline": "judge:openai:gpt-4o", "style": "gpt4v", "shots": 0},
            {"name": "GPT-4V style few-shot", "baseline": "judge:openai:gpt-4o", "style": "gpt4v", "shots": 6},
            {"name": "Gemini zero-shot", "baseline": "judge:gemini:gemini-1.5-pro", "style": "gemini", "shots": 0},
            {"name": "Gemini few-shot", "baseline": "judge:gemini:gemini-1.5-pro", "style": "gemini", "shots": 6},
        ],
    },
    "slots": {
        "title": "Ablation of the λ-representation's slots (SR / AR / NR)",
        "row": [
            {"name": "SR+AR+NR", "slots": ["sr", "ar", "nr"]},
            {"name": "SR+AR", "slots": ["sr", "ar"]},
            {"name": "SR+NR", "slots": ["sr", "nr"]},
            {"name": "AR+NR", "slots": ["ar", "nr"]},
            {"name": "SR only", "slots": ["sr"]},
            {"name": "AR only", "slots": ["ar"]},
            {"name": "NR only", "slots": ["nr"]},
        ],
    },
    "attention": {
        "title": "Decoder attention: cross vs self",
        "row": [
            {"name": "cross-attention", "set": ["decoder.attention=cross"]},
            {"name": "self-attention", "set": ["decoder.attention=self"]},
        ],
    },
    "unfrozen": {
        "title": "Frozen vs fine-tuned image backbones",
        "row": [
            {"name": "frozen"},
            {"name": "unfrozen (all image backbones)", "unfreeze": []},
        ],
    },
    "sr-backbones": {"title": "SR backbones, one at a time", "row": []},  # rows: sr_backbone_rows
}


def table_names() -> list[str]:
    return list(BUILTIN)


def load_table(name: str) -> Table:
    """A built-in table by name, or a TOML table file by path."""
    if name in BUILTIN:
        return parse_table(BUILTIN[name], name, f"built-in table {name!r}")
    path = Path(name)
    if not (name.endswith(".toml") or path.exists()):
        raise SpomError(f"unknown table {name!r} (built in: {', '.join(BUILTIN)}; or a .toml file)")
    where = f"table file {name}"
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SpomError(f"{where}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SpomError(f"{where}: cannot be read ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise SpomError(f"{where}: invalid TOML ({e})") from None
    return parse_table(data, path.stem, where)


def sr_backbone_rows(sources: list[str]) -> list[Row]:
    """sr-backbones: the preset's SR sources one at a time, then all of them."""
    rows = [Row(name=f"SR = {s}", slots=["sr"], sr=[s]) for s in sources]
    return rows + ([Row(name="SR = all of them", slots=["sr"])] if len(sources) > 1 else [])


def parse_table(data: dict, name: str, where: str) -> Table:
    unknown = sorted(set(data) - TABLE_KEYS)
    if unknown:
        raise SpomError(f"{where}: unknown field {unknown[0]!r} (known: {', '.join(sorted(TABLE_KEYS))})")
    for key in ("name", "title", "preset"):
        if key in data and not (isinstance(data[key], str) and data[key]):
            raise SpomError(f"{where}: field {key!r} must be a non-empty string")
    rows = data.get("row", [])
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise SpomError(f"{where}: 'row' must be an array of tables ([[row]])")
    if not rows and name != "sr-backbones":
        raise SpomError(f"{where}: no rows (add [[row]] tables)")
    parsed = [_row(r, f"{where}: row {i + 1}") for i, r in enumerate(rows)]
    seen: dict[str, str] = {}
    for r in parsed:
        if r.slug in seen:
            raise SpomError(f"{where}: rows {seen[r.slug]!r} and {r.name!r} share the name (folder {r.slug!r})")
        seen[r.slug] = r.name
    return Table(data.get("name", name), parsed, data.get("title", ""), data.get("preset"), where)


def _row(d: dict, where: str) -> Row:
    name = d.get("name")
    if not isinstance(name, str) or not name.strip():
        raise SpomError(f"{where}: field 'name' must be a non-empty string")
    where = f"{where} ({name!r})"
    baseline = d.get("baseline")
    if baseline is None:
        known = MODEL_KEYS
    elif baseline in BASELINES:
        known = {"name", "baseline"}
    elif isinstance(baseline, str) and re.fullmatch(r"judge:(openai|gemini|hf):.+", baseline):
        known = JUDGE_KEYS
    else:
        raise SpomError(f"{where}: field 'baseline' must be majority, xiao or judge:<backend>:<model> "
                        f"(got {baseline!r})")
    unknown = sorted(set(d) - known)
    if unknown:
        raise SpomError(f"{where}: unknown field {unknown[0]!r} for a "
                        f"{'model' if baseline is None else str(baseline).split(':')[0]} row "
                        f"(known: {', '.join(sorted(known))})")
    for key in ("preset", "model", "style", "base_url", "api_key_env"):
        if key in d and not (isinstance(d[key], str) and d[key]):
            raise SpomError(f"{where}: field {key!r} must be a non-empty string")
    for key in ("slots", "sr", "set", "unfreeze"):
        if key in d and not (isinstance(d[key], list) and all(isinstance(x, str) and x for x in d[key])):
            raise SpomError(f"{where}: field {key!r} must be a list of strings")
    if d.get("variant", "contrastive") not in VARIANTS:
        raise SpomError(f"{where}: field 'variant' must be one of {', '.join(VARIANTS)} (got {d['variant']!r})")
    if "shots" in d and d["shots"] not in (0, 6):
        raise SpomError(f"{where}: field 'shots' must be 0 or 6 (got {d['shots']!r})")
    return Row(name=name.strip(), baseline=baseline, preset=d.get("preset"), model=d.get("model"), variant=d.get("variant"),
               slots=d.get("slots"), sr=d.get("sr"), set=list(d.get("set", [])), unfreeze=d.get("unfreeze"),
               style=d.get("style"), shots=d.get("shots", 0), base_url=d.get("base_url"),
               api_key_env=d.get("api_key_env"))
