"""The feature store: a split's assembled features as contiguous arrays on disk, read batch by
batch, so that training and evaluation hold one batch in memory whatever the dataset's size.

A table is a folder `<store>/<key>/` of `.npy` files, one per feature key (N × ...), and a
`table.json` naming them. The key is a hash of everything the values depend on (backbone ids,
representation, the content hash of every image, narratives), so an unchanged split finds its
table again and a changed one never reads a stale one. A table is written in a temp folder and
renamed into place whole: an interrupted build leaves no table, only a temp folder that the next
build of the same key removes.

Rows are read with `os.pread`, not a memory map: pages a map has touched count in the process's
RSS until it exits, while the page cache behind pread is the kernel's to reclaim.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import torch

from spom.atomic import writing
from spom.errors import SpomError

FORMAT = 1
_TORCH = {"float16": torch.float16, "float32": torch.float32}


def table_key(parts: dict) -> str:
    """The table key of the JSON-able description `parts`."""
    blob = json.dumps({"format": FORMAT, **parts}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


class StoredArray:
    """One N × ... array of a stored table. `a[idx]` (a LongTensor of row numbers, in any order)
    reads those rows into a tensor of the dtype the in-memory table has (`as_dtype`)."""

    def __init__(self, path: Path, shape: tuple, dtype: str, as_dtype: str):
        self.path = Path(path)
        self.shape = tuple(shape)
        self._np = np.dtype(dtype)
        self._as = _TORCH[as_dtype]
        self.row_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self._np.itemsize
        with open(self.path, "rb") as f:
            np.lib.format.read_magic(f)
            np.lib.format.read_array_header_1_0(f)
            self.offset = f.tell()
        self._fd: int | None = None
        self._pid = None

    def __len__(self) -> int:
        return self.shape[0]

    def _file(self) -> int:
        if self._fd is None or self._pid != os.getpid():  # a forked worker opens its own
            self._fd, self._pid = os.open(self.path, os.O_RDONLY), os.getpid()
        return self._fd

    def __getitem__(self, idx) -> torch.Tensor:
        rows = torch.as_tensor(idx, dtype=torch.long).reshape(-1).tolist()
        out = np.empty((len(rows), *self.shape[1:]), dtype=self._np)
        view = memoryview(out.reshape(-1).view(np.uint8))
        fd, rb = self._file(), self.row_bytes
        start = 0
        while start < len(rows):  # consecutive rows (evaluation's batches) in one read
            end = start + 1
            while end < len(rows) and rows[end] == rows[end - 1] + 1:
                end += 1
            want = (end - start) * rb
            if rows[start] < 0 or rows[end - 1] >= self.shape[0]:
                raise IndexError(f"{self.path}: row out of range")
            got = os.preadv(fd, [view[start * rb:end * rb]], self.offset + rows[start] * rb)
            if got != want:
                raise SpomError(f"{self.path}: feature store file is truncated; delete its folder to rebuild it")
            start = end
        return torch.from_numpy(out).to(self._as)

    def __getstate__(self):  # to another process: by path; it opens the file itself
        return {**self.__dict__, "_fd": None, "_pid": None}

    def __del__(self):
        if self._fd is not None and self._pid == os.getpid():
            os.close(self._fd)


class _ArrayWriter:
    """Rows appended in order to an .npy file with plain writes (no memory map: see the module)."""

    def __init__(self, path: Path, n: int, first: torch.Tensor):
        self.as_dtype = "float16" if first.dtype == torch.float16 else "float32"
        # float32 features that came from float16 cache entries are stored as float16, exactly;
        # values float16 cannot hold (pooled grids) stay float32.
        exact = first.dtype == torch.float16 or torch.equal(first.half().float(), first)
        self.dtype = "float16" if exact else "float32"
        self.shape = (n, *first.shape[1:])
        self.path = path
        self.rows = 0
        self.f = open(path, "wb")
        np.lib.format.write_array_header_1_0(self.f, {"descr": np.dtype(self.dtype).str, "fortran_order": False,
                                                      "shape": self.shape})

    def append(self, t: torch.Tensor) -> None:
        if tuple(t.shape[1:]) != self.shape[1:]:
            raise RuntimeError(f"{self.path.name}: rows of shape {tuple(t.shape[1:])}, table has {self.shape[1:]}")
        rows = t.half() if self.dtype == "float16" else t.float()
        if self.dtype == "float16" and t.dtype != torch.float16 and not torch.equal(rows.float(), t):
            raise RuntimeError(f"{self.path.name}: values not exact in float16")
        self.f.write(rows.contiguous().numpy().tobytes())
        self.rows += len(t)

    def close(self) -> dict:
        self.f.flush()
        os.fsync(self.f.fileno())
        self.f.close()
        if self.rows != self.shape[0]:
            raise RuntimeError(f"{self.path.name}: {self.rows} rows written, {self.shape[0]} expected")
        return {"file": self.path.name, "shape": list(self.shape), "dtype": self.dtype, "as_dtype": self.as_dtype}


class FeatureStore:
    def __init__(self, root):
        self.root = Path(root)

    def _remove_abandoned(self, key: str) -> None:
        """Temp folders of builds of `key` whose process is gone (killed mid-build)."""
        for tmp in self.root.glob(f".{key}.*.tmp"):
            try:
                os.kill(int(tmp.name.split(".")[2]), 0)
            except ProcessLookupError:
                shutil.rmtree(tmp, ignore_errors=True)
            except (ValueError, PermissionError):  # not ours / another user's live process
                pass

    def open(self, key: str) -> dict[str, StoredArray] | None:
        """The table `key`, or None when there is none (or an unreadable one, which is removed)."""
        folder = self.root / key
        try:
            meta = json.loads((folder / "table.json").read_text())
            arrays = {k: StoredArray(folder / a["file"], a["shape"], a["dtype"], a["as_dtype"])
                      for k, a in meta["arrays"].items()}
            for a in arrays.values():  # a torn or truncated file: rebuild rather than misread
                if a.path.stat().st_size != a.offset + a.row_bytes * len(a):
                    raise ValueError(f"{a.path.name}: wrong size")
            return arrays
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError) as e:
            from spom.runlog import log

            log.warning(f"warning: feature store table {folder} is unreadable ({e}); rebuilding it")
            shutil.rmtree(folder, ignore_errors=True)
            return None

    def write(self, key: str, n: int, chunks) -> dict[str, StoredArray]:
        """Write the table `key` of n rows from `chunks` (dicts of key → rows, in order), then
        rename it into place; returns it opened. If another process put the same table in place
        first, its copy is kept (the same values: the key says so)."""
        with writing(self.root / key):  # a full disk: one line naming the table
            return self._write(key, n, chunks)

    def _write(self, key: str, n: int, chunks) -> dict[str, StoredArray]:
        self._remove_abandoned(key)
        tmp = self.root / f".{key}.{os.getpid()}.tmp"
        tmp.mkdir(parents=True)
        writers: dict[str, _ArrayWriter] = {}
        try:
            for chunk in chunks:
                for name, t in chunk.items():
                    if name not in writers:
                        writers[name] = _ArrayWriter(tmp / f"{len(writers)}.npy", n, t)
                    writers[name].append(t)
            meta = {"format": FORMAT, "rows": n, "arrays": {k: w.close() for k, w in writers.items()}}
            (tmp / "table.json").write_text(json.dumps(meta, indent=1))
            try:  # files fsynced, folder not: a rename lost in a power cut means a rebuild
                tmp.rename(self.root / key)
            except OSError:  # put in place by a concurrent build meanwhile
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            for w in writers.values():
                w.f.close()
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        table = self.open(key)
        if table is None:  # deleted under us
            raise SpomError(f"{self.root / key}: feature store table vanished after writing")
        return table


FEATURES_IN = ("auto", "memory", "disk")


def available_memory() -> int | None:
    """Bytes of memory available now (Linux: MemAvailable), else the machine's total, else None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def choose_store(features_in: str, need_bytes: int, root) -> FeatureStore | None:
    """Where a run's tables live: "memory", "disk" (a FeatureStore under root) or "auto": on disk
    when in memory they would take more than a quarter of the memory available now (the store
    costs little time, running out of memory costs the run)."""
    if features_in not in FEATURES_IN:
        raise SpomError(f"--features-in {features_in!r}: must be one of {', '.join(FEATURES_IN)}")
    if features_in == "memory":
        return None
    if features_in == "auto":
        available = available_memory()
        if available is None or need_bytes <= available // 4:
            return None
        from spom.runlog import log

        log.info(f"features: kept on disk (feature store {root}): in memory they would take "
                 f"~{need_bytes / 2**30:.1f} GiB of the {available / 2**30:.1f} GiB available")
    return FeatureStore(root)
