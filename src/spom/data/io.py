"""JSON and JSON-lines files of datasets, sources and checkpoints, read with one-line errors
naming the file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

from spom.errors import SpomError


def loads(text: str | bytes, where) -> object:
    """json.loads, every refusal a SpomError naming `where`: besides malformed JSON, Python's json
    refuses nesting deeper than its recursion limit (RecursionError) and integers of more than
    4,300 digits (ValueError)."""
    try:
        return json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SpomError(f"{where}: not valid JSON ({e})") from None
    except RecursionError:
        raise SpomError(f"{where}: not valid JSON (nested too deeply to read)") from None
    except ValueError:  # the int(str) limit (its message suggests sys.set_int_max_str_digits)
        raise SpomError(f"{where}: not valid JSON (a number of more than 4,300 digits)") from None


def read_json(path: Path):
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SpomError(f"{path}: not valid JSON ({e})") from None
    return loads(text, path)


def parse_jsonl(text: str, path: Path) -> Iterator[tuple[int, object]]:
    """(line number, value) for each non-blank line of JSON-lines `text` read from `path`."""
    for n, line in enumerate(text.splitlines(), 1):
        if line.strip():
            yield n, loads(line, f"{path} line {n}")


def read_jsonl(path: Path) -> list:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SpomError(f"{path}: cannot read ({e})") from None
    return [value for _, value in parse_jsonl(text, path)]
