"""JSON and JSON-lines files of datasets and sources, read with one-line errors naming the file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

from spom.errors import SpomError


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SpomError(f"{path}: not valid JSON ({e})") from None


def parse_jsonl(text: str, path: Path) -> Iterator[tuple[int, object]]:
    """(line number, value) for each non-blank line of JSON-lines `text` read from `path`."""
    for n, line in enumerate(text.splitlines(), 1):
        if line.strip():
            try:
                yield n, json.loads(line)
            except json.JSONDecodeError as e:
                raise SpomError(f"{path} line {n}: not valid JSON ({e.msg})") from None


def read_jsonl(path: Path) -> list:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SpomError(f"{path}: cannot read ({e})") from None
    return [value for _, value in parse_jsonl(text, path)]
