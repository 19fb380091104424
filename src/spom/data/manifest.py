"""A user's own data: a CSV or JSON-lines manifest of (instruction, before, after, label) rows.

Optional columns: split (train/valid/test; rows without one go to `default_split`), task; any
other column is kept in the episode's info entry, except the fields the import writes there
itself (RESERVED): such a column is refused, never let replace the instruction or the label.
Relative image paths resolve against the manifest's folder. A row without a label (no column,
or an empty cell) is unlabelled: such a dataset serves `spom predict` and `spom eval
--no-labels` only. Every row is checked, each image decoded whole, before anything is written,
so a bad manifest leaves the output folder as it was.
"""

from __future__ import annotations

import csv
import hashlib
import io
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from spom.data.build import resumable_build
from spom.data.images import IMAGE_SUFFIXES, image_error
from spom.data.io import parse_jsonl
from spom.data.layout import SPLITS
from spom.errors import SpomError

REQUIRED = ("instruction", "before", "after")
# info-entry fields the import writes itself, and the column that gives each
RESERVED = {"description": "the instruction column is 'instruction'",
            "succeeded": "the label column is 'label'",
            "manifest_line": "spom records each row's line there"}
_TRUE, _FALSE = {"true", "1", "yes", "success", "succeeded"}, {"false", "0", "no", "failure", "failed"}


@dataclass
class Row:
    line: int
    instruction: str
    before: Path
    after: Path
    label: bool | None
    split: str
    extra: dict


def _label(value, where: str) -> bool | None:
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    if isinstance(value, bool):
        return value
    if isinstance(value, (int, float)) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
        return value.strip().lower() in _TRUE
    raise SpomError(f"{where}: label {value!r} is not a boolean (true/false, 1/0, yes/no)")


def _records(path: Path):
    """(line number, dict) per row."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise SpomError(f"{path}: cannot read manifest ({e})") from None
    if path.suffix.lower() == ".jsonl":
        for n, rec in parse_jsonl(text, path):
            if not isinstance(rec, dict):
                raise SpomError(f"{path} line {n}: expected a JSON object")
            yield n, rec
    elif path.suffix.lower() == ".csv":
        reader = csv.DictReader(io.StringIO(text, newline=""))  # quoted cells may span lines
        try:
            missing = [c for c in REQUIRED if c not in (reader.fieldnames or [])]
            if missing:
                raise SpomError(f"{path}: no column {', '.join(missing)} (header: "
                                f"{', '.join(reader.fieldnames or []) or 'empty'})")
            for rec in reader:
                if None in rec:
                    raise SpomError(f"{path} line {reader.line_num}: more cells than header columns")
                yield reader.line_num, rec
        except csv.Error as e:  # a cell over csv.field_size_limit() (128 KiB), above all
            raise SpomError(f"{path} line {reader.reader.line_num}: not readable as CSV ({e})") from None
    else:
        raise SpomError(f"{path}: manifest must be .csv or .jsonl")


def _image(value, base: Path, where: str) -> Path:
    if not isinstance(value, str) or not value.strip():
        raise SpomError(f"{where}: empty image path")
    p = Path(value.strip())
    p = p if p.is_absolute() else base / p
    try:
        found = p.exists()
    except OSError as e:  # a name too long for the file system (ENAMETOOLONG)
        raise SpomError(f"{where}: image file not found: {p} ({e.strerror})") from None
    if not found:
        raise SpomError(f"{where}: image file not found: {p}")
    if p.suffix.lower() not in IMAGE_SUFFIXES:
        raise SpomError(f"{where}: {p.name} is not an image file ({', '.join(sorted(IMAGE_SUFFIXES))})")
    why = image_error(p)
    if why:
        raise SpomError(f"{where}: {p} is not a readable image ({why})")
    return p


def read_manifest(path, default_split: str = "test") -> list[Row]:
    path = Path(path)
    try:
        found = path.is_file()
    except OSError as e:  # a name too long for the file system
        raise SpomError(f"{path}: manifest not found ({e.strerror})") from None
    if not found:
        raise SpomError(f"{path}: manifest not found")
    if default_split not in SPLITS:
        raise SpomError(f"--split must be one of {', '.join(SPLITS)} (got {default_split!r})")
    rows = []
    for n, rec in _records(path):
        where = f"{path} line {n}"
        missing = [c for c in REQUIRED if c not in rec]
        if missing:
            raise SpomError(f"{where}: no field {', '.join(missing)}")
        reserved = [c for c in RESERVED if c in rec]
        if reserved:
            raise SpomError(f"{where}: column '{reserved[0]}' would replace the episode's own field "
                            f"({RESERVED[reserved[0]]}); rename or drop it")
        text = rec["instruction"]
        if not isinstance(text, str) or not text.strip():
            raise SpomError(f"{where}: empty instruction")
        split = rec.get("split")
        split = default_split if split is None or split == "" else split
        if split not in SPLITS:
            raise SpomError(f"{where}: split {split!r} is not one of {', '.join(SPLITS)}")
        extra = {k: v for k, v in rec.items()
                 if k not in (*REQUIRED, "label", "split") and v not in (None, "")}
        rows.append(Row(n, text.strip(), _image(rec["before"], path.parent, f"{where} (before)"),
                        _image(rec["after"], path.parent, f"{where} (after)"),
                        _label(rec.get("label"), where), split, extra))
    if not rows:
        raise SpomError(f"{path}: manifest has no rows")
    return rows


def import_manifest(manifest, out, link: bool = False, default_split: str = "test",
                    progress: bool = True) -> Path:
    """Write the manifest's rows at `out` in the SP-RT-1 layout (episode<N> for row N, from 0),
    with card.json. Images are copied, or symlinked with link=True. Rerunning continues."""
    manifest, out = Path(manifest), Path(out)
    rows = read_manifest(manifest, default_split)
    build = {"manifest": str(manifest.resolve()),
             "sha256": hashlib.sha256(manifest.read_bytes()).hexdigest(), "link": link,
             "default_split": default_split}
    card = {"name": manifest.stem, "source": "manifest", "build": build}
    with resumable_build(out, card, "holds another import (other manifest, contents or options); "
                         "use another --out folder", link=link) as writer:
        for i, r in enumerate(tqdm(rows, desc="import", unit="episode", disable=None if progress else True)):
            name = f"episode{i}"
            if not writer.has(name):
                writer.write(name, r.split, r.instruction, r.before, r.after, r.label,
                             {**r.extra, "manifest_line": r.line})
    return out
