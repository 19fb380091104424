"""On-disk cache of frozen features, one file per (backbone id, content hash).

An entry is an uncompressed .npz (a zip whose members carry CRC-32s): a truncated or corrupt
file, or one whose arrays are not the backbone's outputs (other names or shapes), is counted in
`stats["corrupt"]`, removed, and recomputed by the caller. Writes are atomic (temp file +
rename), so an interrupted run never leaves half an entry.

The cache is an optimisation only: an entry that cannot be written (a full or read-only disk)
is a warning, once per cache, and the run goes on without it.
"""

from __future__ import annotations

import hashlib
import io
import shutil
import zipfile
from pathlib import Path

import numpy as np

from spom.atomic import atomic_write_bytes
from spom.errors import SpomError
from spom.runlog import log


def _sha(*parts: bytes) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p)
    return h.hexdigest()


def image_key(image) -> str:
    """sha256 of an image file's bytes, or of an array's / PIL image's RGB pixels and shape."""
    if isinstance(image, (str, Path)):
        from spom.data.images import check_image_file

        check_image_file(Path(image))  # a regular file under the size cap: never /dev/zero or a FIFO
        try:
            return _sha(Path(image).read_bytes())
        except OSError as e:
            raise SpomError(f"{image}: cannot read image file ({e.strerror})") from None
    from spom.data.images import load_rgb

    rgb = load_rgb(image)
    return _sha(f"rgb{rgb.shape}".encode(), rgb.tobytes())


def text_key(text: str) -> str:
    return _sha(b"text:", text.encode("utf-8"))


class FeatureCache:
    def __init__(self, root):
        self.root = Path(root)
        # reused: entries this run wrote itself and read again (a split's instructions, an image
        # in two episodes), so "hits" counts only what an earlier run left
        self.stats = {"hits": 0, "misses": 0, "corrupt": 0, "reused": 0}
        self._warned = False
        self._written: set[Path] = set()

    def _path(self, backbone_id: str, key: str) -> Path:
        bb = hashlib.sha256(backbone_id.encode()).hexdigest()[:16]
        return self.root / bb / key[:2] / f"{key}.npz"

    def get(self, backbone_id: str, key: str, shapes: dict[str, tuple] | None = None) -> dict[str, np.ndarray] | None:
        """The entry's arrays, or None (then computed by the caller). shapes: the array names
        and shapes the backbone gives (features.extract.stored_shapes; a 0 matches any size)."""
        path = self._path(backbone_id, key)
        if not path.exists():
            self.stats["misses"] += 1
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            if arrays.pop("__backbone__").tobytes().decode() != backbone_id:
                raise ValueError("backbone id mismatch")
            if shapes is not None and not _fits(arrays, shapes):
                raise ValueError("not this backbone's outputs")
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):  # a folder too: IsADirectoryError
            self.stats["corrupt"] += 1
            try:
                if path.is_dir():
                    shutil.rmtree(path)
                else:
                    path.unlink()
            except OSError:  # a read-only cache: the entry is recomputed all the same
                pass
            return None
        self.stats["reused" if path in self._written else "hits"] += 1
        return arrays

    def put(self, backbone_id: str, key: str, arrays: dict[str, np.ndarray]) -> None:
        buf = io.BytesIO()
        tag = np.frombuffer(backbone_id.encode(), dtype=np.uint8)
        np.savez(buf, __backbone__=tag, **arrays)
        try:
            # not fsynced: a torn entry fails its CRC or shape check and is recomputed
            atomic_write_bytes(self._path(backbone_id, key), buf.getvalue(), durable=False)
            self._written.add(self._path(backbone_id, key))
        except (OSError, SpomError) as e:  # SpomError: a full or read-only disk (spom.atomic)
            if not self._warned:
                log.warning(f"warning: feature cache {self.root} cannot be written ({e}); going on without "
                            "caching, so features are computed again next time")
                self._warned = True


def _fits(arrays: dict[str, np.ndarray], shapes: dict[str, tuple]) -> bool:
    return arrays.keys() == shapes.keys() and all(
        len(a.shape) == len(shapes[k]) and all(want in (0, got) for got, want in zip(a.shape, shapes[k]))
        for k, a in arrays.items())
