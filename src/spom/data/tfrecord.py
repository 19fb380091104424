"""TFRecord files and tf.train.Example messages, read without TensorFlow (tests/formats.py
writes them, for the tests and benchmarks).

A TFRecord file is a sequence of records, each framed as
    uint64 length | uint32 masked_crc32c(length bytes) | data | uint32 masked_crc32c(data)
(little-endian). A tf.train.Example is the protobuf message
    Example { Features features = 1; }
    Features { map<string, Feature> feature = 1; }
    Feature { oneof { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
with each *List holding `repeated <type> value = 1` (floats and ints packed). Only that message is
needed, so its wire format is decoded here directly; values are decoded only for the features
asked for, which keeps reading a many-megabyte episode cheap when only its text is wanted.
"""

from __future__ import annotations

import struct

import numpy as np

from spom.errors import SpomError

_MASK_DELTA = 0xA282EAD8
_HEADER = struct.Struct("<QI")
_CRC = struct.Struct("<I")
# A record larger than this is a corrupt length field, not an episode (RT-1's are tens of MB).
MAX_RECORD_BYTES = 1 << 31


def _crc32c():
    try:
        import crc32c
    except ImportError:
        raise SpomError("reading TFRecord files needs the 'crc32c' package: "
                        "pip install 'spom[robot]'") from None
    return crc32c.crc32c


def masked_crc32c(data) -> int:
    crc = _crc32c()(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def read_record_at(f, where: str) -> bytes | None:
    """The record starting at f's position, CRCs checked; None at a clean end of file.
    `where` ("<file>: episode 3 (record 1)") starts error messages."""
    header = f.read(_HEADER.size)
    if not header:
        return None
    if len(header) < _HEADER.size:
        raise SpomError(f"{where}: truncated record header ({len(header)} of 12 bytes)")
    length, length_crc = _HEADER.unpack(header)
    if masked_crc32c(header[:8]) != length_crc:
        raise SpomError(f"{where}: bad CRC of the record length (corrupt file)")
    if length > MAX_RECORD_BYTES:
        raise SpomError(f"{where}: implausible record length {length}")
    data = f.read(length)
    footer = f.read(_CRC.size)
    if len(data) < length or len(footer) < _CRC.size:
        raise SpomError(f"{where}: truncated record ({len(data)} of {length} data bytes)")
    if masked_crc32c(data) != _CRC.unpack(footer)[0]:
        raise SpomError(f"{where}: bad CRC of the record data (corrupt file)")
    return data


# --- protobuf wire format ---------------------------------------------------------------------

def _varint(buf, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise ValueError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def _fields(buf):
    """Yield (field number, wire type, value) of a message; LEN values as memoryview slices."""
    pos, end = 0, len(buf)
    while pos < end:
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 2:
            n, pos = _varint(buf, pos)
            if pos + n > end:
                raise ValueError("truncated length-delimited field")
            value, pos = buf[pos:pos + n], pos + n
        elif wire in (5, 1):
            n = 4 if wire == 5 else 8
            if pos + n > end:
                raise ValueError("truncated fixed-size field")
            value, pos = buf[pos:pos + n], pos + n
        else:
            raise ValueError(f"unsupported wire type {wire}")
        yield number, wire, value


def _signed64(v: int) -> int:
    return v - (1 << 64) if v >= 1 << 63 else v


class Example:
    """A parsed tf.train.Example: feature names, with values decoded on access."""

    def __init__(self, data: bytes):
        self._raw: dict[str, memoryview] = {}
        try:
            for number, wire, features in _fields(memoryview(data)):
                if number != 1 or wire != 2:
                    continue
                for n, w, entry in _fields(features):
                    if n != 1 or w != 2:
                        continue
                    key, value = None, memoryview(b"")
                    for fn, fw, v in _fields(entry):
                        if fn == 1 and fw == 2:
                            key = bytes(v).decode("utf-8")
                        elif fn == 2 and fw == 2:
                            value = v
                    if key is not None:
                        self._raw[key] = value
        except (ValueError, UnicodeDecodeError) as e:
            raise ValueError(f"not a tf.train.Example ({e})") from None

    def __contains__(self, key: str) -> bool:
        return key in self._raw

    def keys(self):
        return self._raw.keys()

    def kind(self, key: str) -> str | None:
        """'bytes', 'float', 'int64', or None for an empty Feature."""
        for number, _, _ in _fields(self._raw[key]):
            return {1: "bytes", 2: "float", 3: "int64"}.get(number)
        return None

    def _list(self, key: str, number: int, kind: str):
        values = []
        for n, _, lst in _fields(self._raw[key]):
            if n != number:
                raise ValueError(f"feature {key!r} is a {self.kind(key)} list, not {kind}")
            values.append(lst)
        return values

    def count(self, key: str) -> int:
        """Number of values of a bytes feature, without copying them."""
        return sum(1 for lst in self._list(key, 1, "bytes") for n, w, _ in _fields(lst) if n == 1 and w == 2)

    def bytes_list(self, key: str, picks=None) -> list[bytes]:
        """All values, or those at positions `picks` (copying only those)."""
        views = [v for lst in self._list(key, 1, "bytes") for n, w, v in _fields(lst)
                 if n == 1 and w == 2]
        return [bytes(views[i]) for i in (range(len(views)) if picks is None else picks)]

    def float_list(self, key: str) -> np.ndarray:
        parts = []
        for lst in self._list(key, 2, "float"):
            for n, w, v in _fields(lst):
                if n != 1:
                    continue
                if w not in (2, 5) or len(v) % 4:  # packed (wire 2) or one value (wire 5): float32
                    raise ValueError(f"feature {key!r}: malformed float values")
                parts.append(np.frombuffer(v, dtype="<f4"))
        return np.concatenate(parts) if parts else np.zeros(0, np.float32)

    def int64_list(self, key: str) -> np.ndarray:
        out = []
        for lst in self._list(key, 3, "int64"):
            for n, w, v in _fields(lst):
                if n != 1:
                    continue
                if w == 0:
                    out.append(_signed64(v))
                elif w != 2:  # one value (wire 0) or packed (wire 2)
                    raise ValueError(f"feature {key!r}: malformed int64 values")
                else:
                    pos = 0
                    while pos < len(v):
                        x, pos = _varint(v, pos)
                        out.append(_signed64(x))
        return np.asarray(out, dtype=np.int64)
