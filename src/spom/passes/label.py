"""`spom label`: P(success), the decision and the operating point of every episode, one row an
episode, as JSON lines (FILE.jsonl) or Parquet (FILE.parquet).

Resumable: the episodes are cut into chunks of `batch`; each chunk's rows are written, atomically,
as FILE.parts/part-<chunk>.jsonl the moment they are known, and FILE is made from the parts, in
order, at the end (under one temp name, then renamed). A rerun after a kill at any point keeps
every part whose episodes are that chunk's and computes only the others, so it ends with the
bytes an uninterrupted run writes. FILE.parts/job.json says what the parts were computed with
(the checkpoint's config, the operating point, the precision, the episodes, the chunk size); parts
of another job are refused, not mixed in. FILE.parts stays after the end so that a rerun is
instant; delete it once FILE is final.

Before the model runs, the chunks' features go through the feature cache (passes.features, the
units the Ray pipeline runs too), so the Ray pass writes the same bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from tqdm.auto import tqdm

from spom.atomic import atomic_write_bytes, atomic_write_json, writing
from spom.errors import SpomError
from spom.passes.features import features_pass

COLUMNS = ("episode", "split", "instruction", "p_success", "success", "decision", "threshold",
           "operating_point", "label")
FORMATS = {".jsonl": "jsonl", ".parquet": "parquet"}


def out_format(path) -> str:
    """'jsonl' or 'parquet' from --out's suffix; Parquet needs pyarrow (the robot extra)."""
    fmt = FORMATS.get(Path(path).suffix.lower())
    if fmt is None:
        raise SpomError(f"--out {path}: give a .jsonl (JSON lines) or .parquet file")
    if fmt == "parquet":
        try:
            import pyarrow  # noqa: F401
            import pyarrow.parquet  # noqa: F401
        except ImportError:
            raise SpomError(f"--out {path}: Parquet needs pyarrow: pip install 'spom[robot]' "
                            "(or write .jsonl)") from None
    return fmt


def parts_dir(out) -> Path:
    out = Path(out)
    return out.with_name(out.name + ".parts")


def job_identity(pred, chunks: list, mine, batch: int) -> dict:
    """What the rows depend on, so that a rerun never mixes in parts of another job. chunks:
    every chunk of the selection; mine: the indices of this shard's."""
    config = hashlib.sha256(json.dumps(pred.config, sort_keys=True).encode()).hexdigest()
    ids = hashlib.sha256("\n".join(f"{k} {e.split}/{e.id}" for k in mine for e in chunks[k]).encode()).hexdigest()
    return {"spom_label_parts": 1, "checkpoint_config_sha256": config,
            "operating_point": pred.operating_point.to_dict(), "precision": pred.precision, "batch": batch,
            "chunks": [mine[0], mine[-1] + 1] if mine else [], "episodes": sum(len(chunks[k]) for k in mine),
            "episode_ids_sha256": ids}


class Parts:
    """FILE.parts/: job.json and one part file of rows per chunk."""

    def __init__(self, out, job: dict):
        self.dir = parts_dir(out)
        self.job = job

    def open(self) -> None:
        """Checks job.json against this job (writing it when new) and removes the temp files a
        kill while writing a part leaves."""
        path = self.dir / "job.json"
        if path.exists():
            try:
                had = json.loads(path.read_text())
            except (OSError, ValueError):
                had = None
            if had != self.job:
                differ = [k for k in self.job if not isinstance(had, dict) or had.get(k) != self.job[k]]
                raise SpomError(f"{path}: the parts there were written by another label job (differs in: "
                                f"{', '.join(differ) or 'format'}); delete {self.dir} or give another --out")
        else:
            atomic_write_json(path, self.job)
        for tmp in self.dir.glob(".part-*.tmp"):
            tmp.unlink(missing_ok=True)

    def path(self, k: int) -> Path:
        return self.dir / f"part-{k:06d}.jsonl"

    def done(self, k: int, episodes) -> bool:
        """Part k is there and holds exactly these episodes' rows (else it is computed again)."""
        try:
            rows = [json.loads(line) for line in self.path(k).read_text(encoding="utf-8").splitlines()]
        except (OSError, ValueError):
            return False
        return [r.get("episode") if isinstance(r, dict) else None for r in rows] == [e.id for e in episodes]

    def write(self, k: int, rows: list[dict]) -> None:
        atomic_write_bytes(self.path(k), "".join(row_line(r) for r in rows).encode("utf-8"))


def row_line(row: dict) -> str:
    return json.dumps(row, ensure_ascii=False, allow_nan=False) + "\n"


def label_rows(pred, episodes, cache) -> list[dict]:
    """One row per episode: the model on the chunk (features from the cache)."""
    probs = pred.predict_episodes(episodes, cache, progress=False)
    point = pred.operating_point
    return [{"episode": e.id, "split": e.split, "instruction": e.instruction, "p_success": float(p),
             "success": d == "success", "decision": str(d), "threshold": float(point.threshold),
             "operating_point": point.name, "label": e.label}
            for e, p, d in zip(episodes, probs, point.decide_many(probs))]


def pending_chunks(parts: Parts, chunks: list, mine) -> list[int]:
    return [k for k in mine if not parts.done(k, chunks[k])]


def label_pass(pred, chunks: list, mine, universe, out, cache, batch: int, progress: bool = True) -> dict:
    """Rows for the episodes of chunks[k], k in mine (a shard's chunks of the selection), into
    `out` (format from its suffix), in one process. universe: every selected episode (the
    features pass's text units). Returns {"episodes", "chunks", "computed", "kept", "features"}
    (chunks computed now and kept from an earlier run; the feature counts of those computed)."""
    fmt = out_format(out)
    parts = Parts(out, job_identity(pred, chunks, mine, batch))
    parts.open()
    todo = pending_chunks(parts, chunks, mine)
    counts = features_pass(pred.pool, [chunks[k] for k in todo], cache, universe, progress=progress)
    for k in tqdm(todo, desc="label", unit="chunk", disable=None if progress else True):
        parts.write(k, label_rows(pred, chunks[k], cache))
    combine(parts, mine, out, fmt)
    return {"episodes": sum(len(chunks[k]) for k in mine), "chunks": len(mine), "computed": len(todo),
            "kept": len(mine) - len(todo), "features": counts}


def combine(parts: Parts, mine, out, fmt: str) -> None:
    """FILE from the parts of chunks `mine`, in order, a part at a time (bounded memory), under
    one temp name (.FILE.tmp: a kill leaves it for the next run to replace), fsynced, renamed.
    No chunk (a shard past the last chunk): an empty file, so that shards still concatenate."""
    out = Path(out)
    tmp = out.with_name(f".{out.name}.tmp")
    with writing(out):
        out.parent.mkdir(parents=True, exist_ok=True)
        try:
            if fmt == "jsonl":
                with open(tmp, "wb") as f:
                    for k in mine:
                        f.write(parts.path(k).read_bytes())
                    f.flush()
                    os.fsync(f.fileno())
            else:
                _write_parquet(tmp, (parts.path(k) for k in mine))
            os.replace(tmp, out)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        fd = os.open(out.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        except OSError:  # a file system without fsync of folders
            pass
        finally:
            os.close(fd)


def _write_parquet(path: Path, part_files) -> None:
    """One row group per part, with a fixed schema (an all-unlabelled part has the label type)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema([("episode", pa.string()), ("split", pa.string()), ("instruction", pa.string()),
                        ("p_success", pa.float64()), ("success", pa.bool_()), ("decision", pa.string()),
                        ("threshold", pa.float64()), ("operating_point", pa.string()), ("label", pa.bool_())])
    with pq.ParquetWriter(path, schema) as writer:
        for part in part_files:
            rows = [json.loads(line) for line in part.read_text(encoding="utf-8").splitlines()]
            writer.write_table(pa.Table.from_pylist(rows, schema=schema))
    fd = os.open(path, os.O_RDONLY)  # ParquetWriter closed the file: reopened to fsync it
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
