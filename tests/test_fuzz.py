"""Fuzzing every reader of user-supplied input (hypothesis): any input gives a result or a
SpomError with a one-line message, never another exception, and never hangs.

Inputs start valid (a dataset, a manifest, TFRecord shards, a LeRobot folder, images, preset
files, a trained checkpoint) and are then mutated: fields replaced by other JSON / TOML values
or deleted, files truncated, bytes flipped or inserted, CRCs recomputed so the parser behind
them is reached, parquet columns dropped or retyped. Seeds are fixed (derandomize), so a run
is reproducible; a failure prints the smallest input hypothesis found.

A bug found and fixed keeps a minimal reproducer as a plain test at the end of its section (a
comment says what it raised before). A bug found but not fixed yet is pinned there as an
xfail(strict=True) naming the file and line, and the fuzz test above it leaves those inputs out
until the fix (which turns the xfail into a failure: XPASS(strict)); none is pinned now.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import importlib
import io
import json
import pkgutil
import shutil
import signal
import struct
import tempfile
import zlib
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from PIL import Image

import formats  # tests/formats.py: writers of the robot formats
import spom
from spom.errors import SpomError

# hypothesis also draws the constants written in the local modules loaded (spom's source): every
# spom module is loaded first, so the examples are those of this commit whether this file runs
# alone or in the whole suite.
for _module in pkgutil.walk_packages(spom.__path__, "spom."):
    if not _module.name.endswith("__main__"):  # (runs the CLI)
        importlib.import_module(_module.name)

# Each test sets its max_examples; the whole file takes one to two minutes on a shared 2-core
# machine. report_multiple_bugs=False: the first bug found is shrunk and reported, quickly.
FUZZ = settings(derandomize=True, deadline=None, database=None, max_examples=60, report_multiple_bugs=False,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])
LIMIT_S = 20  # one reader call taking longer than this is a hang


# --- the property ---------------------------------------------------------------------------

class Hang(BaseException):
    """A reader gave no answer within LIMIT_S seconds. (Not an Exception: the `except Exception`
    of a reader or library must not swallow it.)"""


@contextlib.contextmanager
def time_limit(seconds: float):
    def alarm(signum, frame):
        raise Hang(f"no answer within {seconds} s")

    old = signal.signal(signal.SIGALRM, alarm)
    # Repeating: an alarm that lands in a __del__ (garbage collection) is swallowed there.
    signal.setitimer(signal.ITIMER_REAL, seconds, 0.5)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def answer(fn, *args, names=(), **kwargs):
    """fn's result, or the SpomError it raised (its message one line, as the CLI prints it,
    once the user's own `names` are left out: a file name may hold a newline). Any other
    exception, or no answer within LIMIT_S, fails the property."""
    with time_limit(LIMIT_S):
        try:
            return fn(*args, **kwargs)
        except SpomError as e:
            message = str(e)
            for name in names:
                message = message.replace(str(name), "")
            assert message and "\n" not in message and "\r" not in message, f"not one line: {message!r}"
            return e


def ok(result) -> bool:
    return not isinstance(result, SpomError)


# --- mutation builders ----------------------------------------------------------------------

TEXT = st.text(max_size=12) | st.sampled_from(
    ["", " ", "\x00", "\t\n", "é", "🤖", "\ud7ff", "a" * 300, "../../etc/passwd", "train", "test",
     "episode0", "null", "1e999", "NaN", "-0", "0x10", "true", "{", "[", "\"", "\\", "%s", "{0}", "a:b"])
# JSON leaves. (json.dumps cannot write integers beyond the 4,300-digit limit of int(str): the
# "limits" byte edit below puts them, and nesting deeper than the recursion limit, in the bytes.)
JSON_LEAF = (st.none() | st.booleans() | st.integers(-2**70, 2**70)
             | st.sampled_from([0, 1, -1, 2, 2**31, 2**63, -2**63, 2**64, 10**30])
             | st.floats() | TEXT)
JSON = st.recursive(JSON_LEAF, lambda c: st.lists(c, max_size=4) | st.dictionaries(TEXT, c, max_size=4),
                    max_leaves=8)


def _paths(value, prefix=()):
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, (*prefix, i))


def _get(value, path):
    for p in path:
        value = value[p]
    return value


def mutate_json(data, value, leaves=JSON, most: int = 3):
    """`value` (a JSON tree) with 1..most edits at random places: a value replaced (by another
    JSON value, or by one of another type: "1" for 1), a key or item deleted, a junk key
    inserted, a value wrapped in a list."""
    value = copy.deepcopy(value)
    for _ in range(data.draw(st.integers(1, most), label="edits")):
        path = data.draw(st.sampled_from(list(_paths(value))), label="path")
        op = data.draw(st.sampled_from(["replace", "retype", "delete", "insert", "wrap"]), label="op")
        old = _get(value, path)
        if op == "replace":
            new = data.draw(leaves, label="new")
        elif op == "retype":
            new = (json.dumps(old) if not isinstance(old, str) else
                   data.draw(st.sampled_from([None, 0, 1.5, True, [old], {"v": old}])))
        elif op == "wrap":
            new = [old]
        elif op == "insert":
            if isinstance(old, dict):
                old[data.draw(TEXT, label="key")] = data.draw(leaves, label="new")
            elif isinstance(old, list):
                old.insert(data.draw(st.integers(0, len(old))), data.draw(leaves, label="new"))
            continue
        else:  # delete
            if not path:
                continue
            parent = _get(value, path[:-1])
            del parent[path[-1]]
            continue
        if path:
            _get(value, path[:-1])[path[-1]] = new
        else:
            value = new
    return value


def mutate_bytes(data, raw: bytes, most: int = 3) -> bytes:
    """`raw` with 1..most byte-level edits: truncated, bytes overwritten / inserted / deleted /
    duplicated, a BOM or bytes that are not UTF-8 put in, or replaced by noise."""
    b = bytearray(raw)
    for _ in range(data.draw(st.integers(1, most), label="byte edits")):
        op = data.draw(st.sampled_from(["truncate", "flip", "insert", "delete", "dup", "bom",
                                        "not-utf8", "nul", "noise", "limits"]), label="byte op")
        i = data.draw(st.integers(0, len(b)), label="at")
        if op == "truncate":
            del b[i:]
        elif op == "flip" and i < len(b):
            b[i] = data.draw(st.integers(0, 255), label="byte")
        elif op == "insert":
            b[i:i] = data.draw(st.binary(min_size=1, max_size=8), label="inserted")
        elif op == "delete":
            del b[i:i + data.draw(st.integers(1, 16))]
        elif op == "dup":
            b[i:i] = b[i:i + data.draw(st.integers(1, 64))]
        elif op == "bom":
            b[0:0] = data.draw(st.sampled_from([b"\xef\xbb\xbf", b"\xff\xfe", b"\xfe\xff"]))
        elif op == "not-utf8":
            b[i:i] = data.draw(st.sampled_from([b"\xff", b"\xc3", b"\xe9t\xe9", b"\xed\xa0\x80"]))
        elif op == "nul":
            b[i:i] = b"\x00"
        elif op == "noise":
            b = bytearray(data.draw(st.binary(max_size=64), label="noise"))
        elif op == "limits":  # what Python's parsers refuse outside their own error types
            b[i:i] = data.draw(st.sampled_from([b"9" * 5000, b"[" * 100_000, b"{\"a\":" * 50_000]))
    return bytes(b)


def json_file_bytes(data, value, leaves=JSON) -> bytes:
    """A JSON file made from `value`: as is, mutated as JSON, or mutated as bytes."""
    how = data.draw(st.sampled_from(["json", "json", "bytes", "both"]), label="how")
    if how in ("json", "both"):
        value = mutate_json(data, value, leaves)
    raw = json.dumps(value, ensure_ascii=data.draw(st.booleans(), label="ascii")).encode("utf-8", "surrogatepass")
    return mutate_bytes(data, raw) if how in ("bytes", "both") else raw


def rewrite_json(data, path: Path) -> None:
    """Mutate a JSON file in place (as bytes when an earlier edit left it unreadable)."""
    try:
        value = json.loads(path.read_bytes())
    except (ValueError, RecursionError):
        path.write_bytes(mutate_bytes(data, path.read_bytes()))
    else:
        path.write_bytes(json_file_bytes(data, value))


@contextlib.contextmanager
def scratch():
    """A temp folder per example (hypothesis runs many examples in one test call)."""
    with tempfile.TemporaryDirectory(prefix="spom-fuzz-") as d:
        yield Path(d)


def encoded(rgb: np.ndarray, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format=fmt, **kw)
    return buf.getvalue()


def tiny_rgb(seed: int = 0, h: int = 8, w: int = 8) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


# --- images: load_rgb, decode_image, image_error, check_encoded -----------------------------

# Valid images of every format and mode PIL writes that a user may hand over.
_MODES = {"PNG": ["RGB", "RGBA", "L", "LA", "P", "1", "I;16", "I"], "JPEG": ["RGB", "L", "CMYK"],
          "BMP": ["RGB", "L", "P", "1"], "GIF": ["P", "L"], "TIFF": ["RGB", "RGBA", "L", "I;16", "F", "CMYK", "1"],
          "WEBP": ["RGB", "RGBA"], "PPM": ["RGB", "L"], "ICO": ["RGBA"], "TGA": ["RGB", "L"]}


@lru_cache(maxsize=None)
def valid_images() -> dict[tuple[str, str], bytes]:
    rgb = tiny_rgb(1, 12, 10)
    out = {}
    for fmt, modes in _MODES.items():
        for mode in modes:
            img = Image.fromarray(rgb).convert(mode) if mode not in ("I;16", "I", "F") else \
                Image.fromarray(rgb[:, :, 0].astype(np.uint16) * 200).convert(mode)
            buf = io.BytesIO()
            try:
                img.save(buf, format=fmt)
            except (OSError, ValueError, KeyError):  # a mode this Pillow does not write in fmt
                continue
            out[fmt, mode] = buf.getvalue()
    return out


def png_with_size(raw: bytes, w: int, h: int) -> bytes:
    """A PNG whose IHDR claims w x h pixels (CRC recomputed, so only the size is wrong)."""
    ihdr = bytearray(raw[16:29])
    ihdr[0:8] = struct.pack(">II", w, h)
    return raw[:16] + bytes(ihdr) + struct.pack(">I", zlib.crc32(b"IHDR" + bytes(ihdr))) + raw[33:]


@st.composite
def image_bytes(draw):
    (fmt, mode), raw = draw(st.sampled_from(sorted(valid_images().items())), label="image")
    how = draw(st.sampled_from(["valid", "mutated", "mutated", "size", "noise"]), label="how")
    if how == "mutated":
        raw = mutate_bytes(draw(st.data()), raw)
    elif how == "size" and fmt == "PNG":
        raw = png_with_size(raw, draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 2**32 - 1)))
    elif how == "noise":
        raw = draw(st.binary(max_size=256))
    return fmt, raw


def assert_rgb(out):
    if ok(out):
        assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3 and out.size, out.shape


@settings(FUZZ, max_examples=400)
@given(image_bytes(), st.integers(1, 100_000))
def test_image_bytes_decode_or_fail_in_one_line(image, max_pixels):
    from spom.data.images import check_encoded, decode_image, load_rgb

    _, raw = image
    assert_rgb(answer(load_rgb, raw))
    assert_rgb(answer(decode_image, raw, "after", max_pixels=max_pixels))
    kept = answer(check_encoded, raw, "step 3 image")
    assert not ok(kept) or kept == raw


@settings(FUZZ, max_examples=300)
@given(image_bytes(), st.sampled_from(sorted({".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff", ".gif", ""})))
def test_image_files_load_or_fail_in_one_line(image, suffix):
    from spom.data.images import image_error, load_rgb

    _, raw = image
    with scratch() as d:
        path = d / f"before{suffix}"
        path.write_bytes(raw)
        assert_rgb(answer(load_rgb, path))
        assert_rgb(answer(load_rgb, str(path), "before"))
        why = answer(image_error, path)
        assert why is None or (isinstance(why, str) and why)
        try:  # a PIL image opened lazily: its pixels are read by load_rgb
            lazy = Image.open(path)
        except Exception:  # PIL's own error, before spom sees anything
            return
        with lazy:
            assert_rgb(answer(load_rgb, lazy))


_DTYPES = [np.uint8, np.uint16, np.int8, np.int16, np.int32, np.int64, np.uint32, np.uint64, np.float16,
           np.float32, np.float64, np.bool_, np.complex64, "U3", "S2", "M8[s]", "m8[s]", "O"]


@st.composite
def arrays(draw):
    dtype = draw(st.sampled_from(_DTYPES), label="dtype")
    shape = draw(hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5)
                 | st.sampled_from([(8, 8, 3), (8, 8, 4), (8, 8, 1), (8, 8), (1, 1, 3), (0, 8, 3), (8, 8, 2)]))
    if dtype == "O":
        return np.array(draw(st.lists(JSON_LEAF, min_size=1, max_size=4)), dtype=object)
    a = draw(hnp.arrays(dtype, shape))
    return a if draw(st.booleans()) else np.asarray(a).T  # also non-contiguous


@settings(FUZZ, max_examples=300)
@given(arrays())
def test_arrays_of_any_dtype_and_shape(a):
    from spom.data.images import array_to_rgb, load_rgb

    assert_rgb(answer(load_rgb, a))
    assert_rgb(answer(array_to_rgb, a, "frame"))


_PIL_MODES = ["1", "L", "P", "RGB", "RGBA", "CMYK", "YCbCr", "LAB", "HSV", "I", "F", "I;16", "I;16L",
              "I;16B", "I;16N", "LA", "PA", "RGBX", "RGBa", "La"]


@settings(FUZZ, max_examples=200)
@given(st.sampled_from(_PIL_MODES), st.integers(0, 6), st.integers(0, 6), st.integers(0, 2**16))
def test_pil_images_of_every_mode(mode, w, h, fill):
    from spom.data.images import load_rgb

    try:
        img = Image.new(mode, (w, h), fill if mode not in ("F",) else float(fill))
    except (ValueError, TypeError, OverflowError):  # not an image PIL makes: nothing to read
        img = Image.new(mode, (w, h))
    if mode == "P" and fill % 2:
        img.info["transparency"] = 0
    assert_rgb(answer(load_rgb, img))


@pytest.mark.parametrize("size", [(0, 0), (0, 5), (5, 0)])
def test_pil_image_without_pixels_is_refused(size):
    # (was read as an empty array, where an array of that shape is refused)
    from spom.data.images import load_rgb

    with pytest.raises(SpomError, match="PIL image: image of .* pixels has no pixels"):
        load_rgb(Image.new("RGB", size))


def test_image_path_too_long_for_the_file_system():
    # (raised OSError ENAMETOOLONG from Path.exists() before load_rgb checked files with os.stat)
    from spom.data.images import load_rgb

    with pytest.raises(SpomError, match=r"^x{300}\.png: cannot read image file"):
        load_rgb("x" * 300 + ".png")
    with pytest.raises(SpomError, match="^before: cannot read image file"):
        load_rgb("x" * 300 + ".png", "before")


# --- operating points: spom.operating.parse / choose ---------------------------------------

SPECS = ["default", "accuracy", "precision:0.95", "recall:0.9", "conformal:0.1", "threshold:0.5"]


@st.composite
def specs(draw):
    how = draw(st.sampled_from(["valid", "value", "text", "bytes"]))
    spec = draw(st.sampled_from(SPECS))
    if how == "value":
        kind = spec.partition(":")[0]
        value = draw(st.floats().map(repr) | st.integers(-2, 2).map(str) | TEXT
                     | st.sampled_from(["", "nan", "inf", "-inf", "1e-300", "0.", ".5", "1_0", " 0.5 ", "0x1p-1"]))
        spec = draw(st.sampled_from([f"{kind}:{value}", f"{kind}:{value}:{value}", f" {kind} :{value}",
                                     f"{kind.upper()}:{value}", f"{kind}{value}"]))
    elif how == "text":
        spec = draw(TEXT)
    elif how == "bytes":
        spec = mutate_bytes(draw(st.data()), spec.encode()).decode("utf-8", "replace")
    return spec


@settings(FUZZ, max_examples=400)
@given(specs(), st.data())
def test_operating_points_parse_and_choose(spec, data):
    from spom.operating import KINDS, OperatingPoint, choose, parse

    parsed = answer(parse, spec)
    if ok(parsed):
        kind, x = parsed
        assert kind in KINDS and (x is None or 0.0 <= x <= 1.0)
    n = data.draw(st.integers(0, 12), label="n")
    how = data.draw(st.sampled_from(["valid", "valid", "junk", "none"]), label="scores")
    if how == "valid":
        labels = data.draw(st.lists(st.booleans(), min_size=n, max_size=n), label="labels")
        probs = data.draw(st.lists(st.floats(0, 1), min_size=n, max_size=n), label="probs")
    elif how == "junk":
        labels = mutate_json(data, [True, False] * (n // 2))
        probs = mutate_json(data, [0.25] * n)
    else:
        labels = probs = None
    point = answer(choose, spec, labels, probs)
    if ok(point):
        assert isinstance(point, OperatingPoint) and np.isfinite(point.threshold)
        assert point.decide(0.5) in ("success", "failure", "unsure")
    reachable = ("default", "threshold") + (("accuracy", "conformal") if how == "valid" and n else ()) + \
        (("recall",) if how == "valid" and any(labels) else ())
    if ok(parsed) and parsed[0] in reachable:
        assert ok(point), point  # well-formed scores: only a precision target may be out of reach


# --- preset files (TOML) and --set ------------------------------------------------------------

TOML_VALUE = st.sampled_from([
    "1", "-1", "0", "+7", "1_000", "0x1F", "0o7", "0b1", "3.5", "1e-4", "-0.0", "inf", "-inf", "nan", "true",
    "false", '""', '"text"', "'literal'", '"""multi\nline"""', '"\\u00e9"', '"\\x"', "[]", "[1, 2]",
    '["efficientnet-lite0:pooled"]', '["a:b", "a:b"]', '["./x:y"]', '["../m:grid"]', "[1, \"a\"]", "[[1], [2]]",
    "{}", "{a = 1}", "1979-05-27", "07:32:00", "1979-05-27T07:32:00Z", "9223372036854775807",
    "9223372036854775808", "1e309", '"offline"', '"paper"', '"self"', '"cross"', '"adam"', "",
    "= 1", "[", "{", '"unterminated', "1 2", "\x00", "é",
])
# TOML that Python cannot hold: more digits than int() reads, nesting deeper than the recursion limit.
TOML_BEYOND = st.sampled_from(["1" * 5000, "-" + "9" * 4301, "[" * 3000 + "]" * 3000,
                               "{a = " * 2000 + "1" + "}" * 2000, "[" * 100000])


def toml_literal(data) -> str:
    return data.draw(TOML_VALUE | st.integers(-2**70, 2**70).map(str) | st.floats().map(repr)
                     | TEXT.map(lambda t: json.dumps(t)) | TEXT | TOML_BEYOND, label="toml value")


@lru_cache(maxsize=None)
def preset_texts() -> dict[str, str]:
    from spom.presets import _builtin_files, get_preset

    out = {f"{name}.toml": f.read_text(encoding="utf-8") for name, f in _builtin_files().items()}
    out["mine.toml"] = get_preset("paper").to_toml()
    return out


def mutate_toml(data, text: str) -> str:
    lines = text.splitlines()
    for _ in range(data.draw(st.integers(1, 4), label="toml edits")):
        op = data.draw(st.sampled_from(["value", "value", "delete", "dup", "key", "table", "bytes"]))
        i = data.draw(st.integers(0, max(len(lines) - 1, 0)), label="line")
        line = lines[i] if lines else ""
        if op == "value" and "=" in line:
            lines[i] = f"{line.partition('=')[0]}= {toml_literal(data)}"
        elif op == "delete" and lines:
            del lines[i]
        elif op == "dup" and lines:
            lines.insert(i, line)
        elif op == "key":
            key = data.draw(st.sampled_from(["name", "base", "sr", "epochs", "d_model", "unfreeze", "narrator",
                                             "grid_pool", "junk", '"quoted key"', "a.b", "train.epochs"]))
            lines.insert(i, f"{key} = {toml_literal(data)}")
        elif op == "table":
            lines.insert(i, data.draw(st.sampled_from(["[train]", "[decoder]", "[representation]", "[junk]",
                                                       "[train.sub]", "[[train]]", "[", "[name]"])))
        elif op == "bytes":
            return mutate_bytes(data, "\n".join(lines).encode()).decode("utf-8", "surrogateescape")
    return "\n".join(lines) + "\n"


@settings(FUZZ, max_examples=400)
@given(st.data())
def test_preset_files(data):
    from spom.presets import Preset, get_preset, load_preset_file

    name, text = data.draw(st.sampled_from(sorted(preset_texts().items())), label="preset")
    text = mutate_toml(data, text)
    stem = data.draw(st.sampled_from([name, "offline.toml", "user.toml", "paper.toml"]), label="file name")
    with scratch() as d:
        path = d / stem
        path.write_bytes(text.encode("utf-8", "surrogateescape"))
        for read in (lambda: load_preset_file(path), lambda: get_preset(str(path))):
            p = answer(read)
            assert not ok(p) or isinstance(p, Preset)


SET_KEYS = ["train.epochs", "train.lr", "train.unfreeze", "train.optimizer", "train.batch_size", "train.seed",
            "decoder.d_model", "decoder.n_heads", "decoder.attention", "decoder.dropout", "decoder.variant",
            "decoder.token_embeddings", "representation.sr", "representation.nr", "representation.grid_pool",
            "representation.narrator", "representation.language", "train.junk", "junk.epochs", "train", ".",
            "", "train.", ".epochs", " train . epochs ", "TRAIN.epochs"]


@settings(FUZZ, max_examples=400)
@given(st.lists(st.data(), min_size=1, max_size=4), st.sampled_from(["offline", "paper"]))
def test_set_values(items, base):
    from spom.presets import Preset, apply_settings, get_preset

    settings_ = []
    for data in items:
        key = data.draw(st.sampled_from(SET_KEYS) | TEXT, label="key")
        sep = data.draw(st.sampled_from(["=", "=", " = ", "==", ":", ""]), label="sep")
        settings_.append(f"{key}{sep}{toml_literal(data)}")
    p = answer(apply_settings, get_preset(base), settings_)
    assert not ok(p) or isinstance(p, Preset)


@settings(FUZZ, max_examples=200)
@given(TEXT | TEXT.map(lambda t: t + ".toml") | st.sampled_from(["offline", "paper", "paper-offline", ".toml", "/", "."]))
def test_preset_names(name):
    from spom.presets import get_preset

    answer(get_preset, name, names=[name])


# --- datasets: info.json and the folder layout (spom.data.layout.read_dataset) ----------------

_PNG, _JPEG = encoded(tiny_rgb(2), "PNG"), encoded(tiny_rgb(3), "JPEG")


@pytest.fixture(scope="module")
def dataset_template(tmp_path_factory) -> Path:
    """A small SP-RT-1 folder (2 episodes a split, one with frames/), written once; each example
    works on a copy."""
    from spom.data.layout import DatasetWriter

    root = tmp_path_factory.mktemp("fuzz-dataset") / "data"
    with DatasetWriter(root) as w:
        n = 0
        for split in ("train", "valid", "test"):
            for i in range(2):
                w.write(f"episode{n}", split, "open the drawer", _PNG, _JPEG, i == 0,
                        {"task": "drawer-open", "failure_mode": None if i == 0 else "early_stop", "seed": n},
                        frames=[_PNG, _JPEG] if i else ())
                n += 1
    return root


def mutate_layout(data, root: Path) -> None:
    """Folder-level damage: images removed, added, corrupted or replaced by folders, frames/
    junk, a split folder that is a file, episode folders renamed, the SP-HSR layout."""
    episodes = sorted(p for p in root.glob("*/episode*") if p.is_dir())
    for _ in range(data.draw(st.integers(0, 3), label="layout edits")):
        op = data.draw(st.sampled_from(["rm-image", "add-image", "corrupt", "dir-image", "frames", "empty",
                                        "split-file", "rename", "hidden", "broken-link", "hsr", "no-info"]))
        ep = data.draw(st.sampled_from(episodes), label="episode")
        if not ep.is_dir():
            continue
        images = sorted(p for p in ep.iterdir() if p.is_file())
        if op == "rm-image" and images:
            data.draw(st.sampled_from(images)).unlink()
        elif op == "add-image":
            suffix = data.draw(st.sampled_from([".png", ".jpg", ".JPG", ".webp", ".tiff", ".txt"]))
            (ep / f"2{suffix}").write_bytes(data.draw(st.sampled_from([_PNG, _JPEG, b"", b"junk"])))
        elif op == "corrupt" and images:
            img = data.draw(st.sampled_from(images))
            img.write_bytes(mutate_bytes(data, img.read_bytes()))
        elif op == "dir-image" and images:
            img = data.draw(st.sampled_from(images))
            img.unlink()
            img.mkdir()
        elif op == "frames":
            frames = ep / "frames"
            if frames.is_dir():
                shutil.rmtree(frames)
            if data.draw(st.booleans()):
                frames.write_bytes(b"not a folder")
            else:
                frames.mkdir()
                for i in range(data.draw(st.integers(0, 3))):
                    (frames / f"{i:03d}{data.draw(st.sampled_from(['.png', '.jpg', '.bin']))}").write_bytes(
                        data.draw(st.sampled_from([_PNG, _JPEG, b"", b"\x89PNG"])))
        elif op == "empty" and images:
            data.draw(st.sampled_from(images)).write_bytes(b"")
        elif op == "split-file":
            split = ep.parent
            shutil.rmtree(split)
            split.write_bytes(b"")
        elif op == "rename":
            new = data.draw(st.sampled_from(["episode", "episode00", "épisode1", "episode 1", "1", "-", "🤖",
                                             "episode99999999999999999999", "EPISODE1"]))
            if not (ep.parent / new).exists():
                ep.rename(ep.parent / new)
        elif op == "hidden":
            (ep.parent / ".cache").mkdir(exist_ok=True)
        elif op == "broken-link" and not (ep / "3.png").is_symlink():  # (an earlier edit may have made it)
            (ep / "3.png").symlink_to(root / "nowhere.png")
        elif op == "hsr" and (root / "info.json").is_file():
            (root / "info.json").rename(root / "hsr_info.json")
            if (root / "test").is_dir():
                (root / "test").rename(root / "hsr_data")
        elif op == "no-info" and (root / "info.json").is_file():
            (root / "info.json").unlink()
        episodes = sorted(p for p in root.glob("*/*") if p.is_dir())
        if not episodes:
            return


def episode_names(root: Path) -> list[str]:
    """The episode folders' names and the info file's keys (the names they should have)."""
    names = [p.name for p in root.glob("*/*")]
    for info in (root / "info.json", root / "hsr_info.json"):
        try:
            value = json.loads(info.read_bytes())
        except (OSError, ValueError, RecursionError):
            continue
        names += list(value) if isinstance(value, dict) else []
    return sorted(set(names), key=len, reverse=True)  # longest first: one name may hold another


def read_everything(root: Path):
    """What spom reads of a dataset folder: the dataset (also strictly), its problems, its card
    and fingerprint."""
    from spom.data.card import dataset_card
    from spom.data.layout import fingerprint, problems_summary, read_dataset

    names = episode_names(root)  # folder names, which messages quote as they are
    ds = answer(read_dataset, root, names=names)
    event(f"dataset {'refused' if not ok(ds) else 'with problems' if ds.problems else 'clean'}")
    answer(read_dataset, root, strict=True, names=names)
    if ok(ds):
        assert isinstance(problems_summary(ds), str)
        card = answer(dataset_card, ds)
        assert not ok(card) or card["episodes"] == len(ds.all_episodes())
        json.dumps(card if ok(card) else None)  # a card is written as JSON
        answer(fingerprint, ds)
        for ep in ds.all_episodes():
            assert isinstance(ep.instruction, str) and ep.instruction.strip() and ep.label in (None, True, False)
    return ds


@settings(FUZZ, max_examples=300)
@given(st.data())
def test_info_json(dataset_template, data):
    with scratch() as d:
        root = d / "data"
        shutil.copytree(dataset_template, root)
        info = json.loads((root / "info.json").read_text())
        (root / "info.json").write_bytes(json_file_bytes(data, info))
        read_everything(root)


@settings(FUZZ, max_examples=250)
@given(st.data())
def test_dataset_folder_layout(dataset_template, data):
    with scratch() as d:
        root = d / "data"
        shutil.copytree(dataset_template, root, symlinks=True)
        mutate_layout(data, root)
        if data.draw(st.booleans(), label="info too"):
            name = "info.json" if (root / "info.json").exists() else "hsr_info.json"
            if (root / name).exists():
                rewrite_json(data, root / name)
        read_everything(root)


def test_dataset_not_a_folder(tmp_path):
    from spom.data.layout import read_dataset

    (tmp_path / "file").write_bytes(b"")
    for root in (tmp_path / "missing", tmp_path / "file", tmp_path):
        assert not ok(answer(read_dataset, root))


# JSON that Python's json module refuses outside JSONDecodeError (RecursionError, ValueError),
# which spom.data.io let through (every JSON file of a dataset, source or checkpoint reads there).
# The fuzz strategies above cannot write these (json.dumps refuses them too).
JSON_BEYOND = {"deep": b"[" * 100_000, "digits": b"1" * 5000, "deep-line": b'{"a": ' + b"[" * 100_000}


@pytest.mark.parametrize("content", sorted(JSON_BEYOND))
def test_info_json_python_cannot_hold(dataset_template, tmp_path, content):
    from spom.data.io import read_jsonl
    from spom.data.layout import read_dataset

    root = shutil.copytree(dataset_template, tmp_path / "data")
    (root / "info.json").write_bytes(JSON_BEYOND[content])
    with pytest.raises(SpomError, match=r"info.json: not valid JSON \((nested too deeply|a number of more than)"):
        read_dataset(root)
    (tmp_path / "episodes.jsonl").write_bytes(b"{}\n" + JSON_BEYOND[content])
    with pytest.raises(SpomError, match=r"episodes.jsonl line 2: not valid JSON"):
        read_jsonl(tmp_path / "episodes.jsonl")


# --- manifests: spom.data.manifest (CSV and JSON lines) ---------------------------------------

COLUMNS = ["instruction", "before", "after", "label", "split", "task", "operator", "", " instruction",
           "Instruction", "before ", "manifest_line", "description", "succeeded", "é", "a,b", 'quo"te']


def manifest_images(folder: Path) -> dict[str, str]:
    """Image paths a manifest cell may hold, by what they point at."""
    (folder / "shots").mkdir()
    (folder / "shots/0.png").write_bytes(_PNG)
    (folder / "shots/1.jpg").write_bytes(_JPEG)
    (folder / "shots/bad.png").write_bytes(b"\x89PNG\r\n\x1a\n junk")
    (folder / "shots/empty.png").write_bytes(b"")
    (folder / "shots/notes.txt").write_bytes(b"hello")
    (folder / "shots/dir.png").mkdir()
    return {"png": "shots/0.png", "jpg": "shots/1.jpg", "abs": str(folder / "shots/0.png"),
            "dotted": "./shots/../shots/1.jpg", "spaced": "  shots/0.png  ", "bad": "shots/bad.png",
            "empty-file": "shots/empty.png", "txt": "shots/notes.txt", "dir": "shots/dir.png",
            "missing": "shots/none.png", "empty": "", "blank": "   ", "nul": "shots/\x000.png",
            "upper": "SHOTS/0.PNG", "root": "/", "url": "https://example.com/0.png", "long": "x" * 300 + ".png"}


VALID_CELL = {"instruction": ["open the drawer", " Close it ", "pick, then place", 'say "hi"', "line\nbreak"],
              "label": ["true", "false", "1", "0", "yes", "No", " SUCCESS ", "failed", ""],
              "split": ["train", "valid", "test", ""], "task": ["drawer-open", "", "1"]}


def cell(data, column: str, images: dict, paths: list):
    """Mostly what a user writes in that column, else junk; image paths are noted in `paths`
    (file names, which messages quote as they are)."""
    key = column.strip().lower()
    value = _cell(data, column, key, images)
    if key in ("before", "after"):
        paths.append(value)
    return value


def _cell(data, column: str, key: str, images: dict):
    if data.draw(st.integers(0, 9), label="junk cell") == 0:
        return data.draw(TEXT | st.sampled_from(["2", "-1", "maybe", "1.0", "TRUE", "Train", "val", " test"]),
                         label=column)
    if key in ("before", "after"):
        valid = ["png", "jpg", "abs", "dotted", "spaced", "upper"]
        if data.draw(st.integers(0, 4), label="other image") == 0:
            return images[data.draw(st.sampled_from(sorted(images)), label=column)]
        return images[data.draw(st.sampled_from(valid), label=column)]
    return data.draw(st.sampled_from(VALID_CELL.get(key, ["x", ""])), label=column)


def csv_bytes(data, images: dict, paths: list) -> bytes:
    header = data.draw(st.permutations(["instruction", "before", "after", "label", "split", "task"])
                       .flatmap(lambda h: st.integers(3, 6).map(lambda n: h[:n]))
                       | st.lists(st.sampled_from(COLUMNS), max_size=8), label="header")
    rows = []
    for _ in range(data.draw(st.integers(0, 4), label="rows")):
        row = [cell(data, c, images, paths) for c in header]
        change = data.draw(st.sampled_from(["none", "none", "none", "short", "long"]), label="row length")
        rows.append(row[:-1] if change == "short" else row + ["extra"] if change == "long" else row)
    buf = io.StringIO()
    quoting = data.draw(st.sampled_from([csv.QUOTE_MINIMAL, csv.QUOTE_MINIMAL, csv.QUOTE_ALL, csv.QUOTE_NONNUMERIC,
                                         csv.QUOTE_NONE]), label="quoting")
    delimiter = data.draw(st.sampled_from([",", ",", ",", ";", "\t"]), label="delimiter")
    options = dict(delimiter=delimiter, escapechar="\\", lineterminator=data.draw(st.sampled_from(["\n", "\r\n", "\r"])))
    try:
        csv.writer(buf, quoting=quoting, **options).writerows([header, *rows])
    except csv.Error:  # (QUOTE_NONE cannot write a lone empty cell)
        buf = io.StringIO()
        csv.writer(buf, **options).writerows([header, *rows])
    text = buf.getvalue()
    encoding = data.draw(st.sampled_from(["utf-8", "utf-8", "utf-8", "utf-8-sig", "utf-16", "latin-1", "cp1252"]),
                         label="encoding")
    raw = text.encode(encoding, "replace") if encoding != "utf-8" else text.encode("utf-8", "surrogatepass")
    return mutate_bytes(data, raw) if data.draw(st.integers(0, 3), label="bytes mutated") == 0 else raw


def jsonl_bytes(data, images: dict, paths: list) -> bytes:
    rows = [{"instruction": "open the drawer", "before": images["png"], "after": images["jpg"], "label": True,
             "split": "train", "task": "drawer-open"} for _ in range(data.draw(st.integers(0, 3), label="rows"))]
    lines = []
    for row in rows:
        value = mutate_json(data, row) if data.draw(st.integers(0, 2), label="row mutated") == 0 else row
        if isinstance(value, dict):
            paths += [str(value[k]) for k in ("before", "after") if k in value]
        lines.append(json.dumps(value, ensure_ascii=False).encode("utf-8", "surrogatepass"))
    raw = b"\n".join(lines) + data.draw(st.sampled_from([b"", b"\n", b"\n\n  \n", b"\n{", b"\n[]"]))
    return mutate_bytes(data, raw) if data.draw(st.integers(0, 3), label="bytes mutated") == 0 else raw


@settings(FUZZ, max_examples=500)
@given(st.data(), st.sampled_from(["runs.csv", "runs.csv", "runs.jsonl", "runs.jsonl", "runs.CSV", "runs.txt"]))
def test_manifests(data, name):
    from spom.data.layout import read_dataset
    from spom.data.manifest import import_manifest, read_manifest

    with scratch() as d:
        images = manifest_images(d)
        path = d / name
        paths = []
        path.write_bytes(jsonl_bytes(data, images, paths) if name.endswith(".jsonl") else csv_bytes(data, images, paths))
        paths = sorted({p.strip() for p in paths if p.strip()}, key=len, reverse=True)
        split = data.draw(st.sampled_from(["test"] * 5 + ["train", "valid", "Test", ""]), label="default split")
        rows = answer(read_manifest, path, split, names=paths)
        event(f"manifest {'read' if ok(rows) else 'refused'}")
        if not ok(rows):
            return
        assert rows and all(r.before.is_file() and r.after.is_file() and r.split in ("train", "valid", "test")
                            for r in rows)
        out = d / "out"
        assert ok(answer(import_manifest, path, out, default_split=split, progress=False))
        ds = read_dataset(out, strict=True)  # what the import wrote reads back whole
        assert len(ds.all_episodes()) == len(rows)


def test_manifest_missing_or_a_folder(tmp_path):
    from spom.data.manifest import read_manifest

    (tmp_path / "dir.csv").mkdir()
    for path in (tmp_path / "none.csv", tmp_path / "dir.csv"):
        assert not ok(answer(read_manifest, path))


@pytest.mark.parametrize("where", ["row", "header"])
def test_manifest_cell_over_the_csv_field_limit(tmp_path, where):
    # (raised _csv.Error: field larger than field limit (131072))
    from spom.data.manifest import read_manifest

    path = tmp_path / "runs.csv"
    big = "x" * 200_000
    path.write_text(f"instruction,before,after\n{big},a.png,b.png\n" if where == "row"
                    else f"instruction,before,after,{big}\nopen it,a.png,b.png,\n")
    line = 2 if where == "row" else 1
    with pytest.raises(SpomError, match=f"runs.csv line {line}: not readable as CSV \\(field larger than field limit"):
        read_manifest(path)


def test_manifest_image_path_too_long_for_the_file_system(tmp_path):
    # (raised OSError ENAMETOOLONG from Path.exists(); the manifest's own path from Path.is_file())
    from spom.data.manifest import read_manifest

    path = tmp_path / "runs.csv"
    path.write_text(f"instruction,before,after\nopen the drawer,{'x' * 300}.png,b.png\n")
    with pytest.raises(SpomError, match=r"runs.csv line 2 \(before\): image file not found: .*File name too long"):
        read_manifest(path)
    with pytest.raises(SpomError, match="manifest not found"):
        read_manifest(tmp_path / ("x" * 300 + ".csv"))


# --- TFRecord and RLDS: spom.data.tfrecord, spom.data.rlds --------------------------------------

FEATURE_VALUES = (st.lists(st.binary(max_size=8), min_size=1, max_size=4)
                  | hnp.arrays(np.float32, st.integers(0, 4))
                  | st.lists(st.integers(-2**63, 2**63 - 1), max_size=4).map(lambda v: np.array(v, np.int64))
                  | st.sampled_from([[b"\xff\xfe"], [b""], [b"  "], np.array([np.nan], np.float32),
                                     np.array([0.5, 1], np.float32), np.array([2], np.int64), [b"x"] * 5]))


def odd_feature(data) -> bytes:
    """A tf.train.Feature whose value list mixes wire types (a writer's bug, or damage)."""
    varint, field = formats._encode_varint, formats._len_field
    items = data.draw(st.lists(st.sampled_from([
        field(1, b"x"),  # a bytes value
        varint(1 << 3 | 0) + varint(5),  # field 1 as a varint
        varint(1 << 3 | 5) + b"\0\0\x80?",  # field 1 as fixed32
        varint(1 << 3 | 1) + b"\0" * 8,  # field 1 as fixed64
        varint(2 << 3 | 2) + b"\x00",  # another field
    ]), max_size=4), label="odd values")
    return field(data.draw(st.sampled_from([1, 2, 3, 7]), label="odd kind"), b"".join(items))


def example_with(entries: dict[str, bytes]) -> bytes:
    """An Example of raw Feature messages; appended to another, its features override (protobuf
    merges the two, the later map entry wins)."""
    field = formats._len_field
    return field(1, b"".join(field(1, field(1, k.encode()) + field(2, v)) for k, v in entries.items()))


def reframe(data, raw: bytes) -> bytes:
    """A TFRecord file whose framing is damaged past its CRCs: a record's length field set to
    another value with its CRC recomputed, so the reader trusts it."""
    offsets, pos = [], 0
    while pos + 12 <= len(raw):
        offsets.append(pos)
        pos += 16 + struct.unpack("<Q", raw[pos:pos + 8])[0]
    if not offsets:
        return raw
    at = data.draw(st.sampled_from(offsets), label="record")
    old = struct.unpack("<Q", raw[at:at + 8])[0]
    new = data.draw(st.sampled_from([0, old - 1, old + 1, old + 1000, 2**31, 2**31 + 1, 2**63, 2**64 - 1])
                    | st.integers(0, 2**64 - 1), label="length") % 2**64
    length = struct.pack("<Q", new)
    return raw[:at] + length + struct.pack("<I", formats.masked_crc32c(length)) + raw[at + 12:]


@settings(FUZZ, max_examples=500)
@given(st.lists(st.binary(max_size=40), max_size=4), st.data())
def test_tfrecord_files(records, data):
    from spom.data.tfrecord import read_record_at

    raw = b"".join(formats.frame_record(r) for r in records)
    how = data.draw(st.sampled_from(["intact", "bytes", "length", "both"]), label="how")
    if how in ("length", "both"):
        raw = reframe(data, raw)
    if how in ("bytes", "both"):
        raw = mutate_bytes(data, raw)
    with scratch() as d:
        path = d / "x.tfrecord"
        path.write_bytes(raw)
        read = []
        with open(path, "rb") as f:
            for i in range(len(raw) // 16 + 2):  # a record takes at least 16 bytes
                r = answer(read_record_at, f, f"{path}: record {i}")
                if r is None or not ok(r):
                    break
                read.append(r)
            else:
                pytest.fail("read more records than the file can hold")
        if how == "intact":
            assert read == records


@settings(FUZZ, max_examples=500)
@given(st.dictionaries(TEXT, FEATURE_VALUES, max_size=4), st.data())
def test_tf_examples(features, data):
    """Example's contract is ValueError (RLDSSource turns it into a SpomError naming the episode);
    a bytes feature's count is the number of values bytes_list gives."""
    from spom.data.tfrecord import Example

    raw = formats.example_bytes(features)
    if features and data.draw(st.booleans(), label="odd"):
        raw += example_with({data.draw(st.sampled_from(sorted(features))): odd_feature(data)})
    if data.draw(st.booleans(), label="mutated"):
        raw = mutate_bytes(data, raw)
    with time_limit(LIMIT_S):
        try:
            ex = Example(raw)
        except ValueError:
            return
        for key in list(ex.keys()):
            got = {}
            for name in ("kind", "count", "bytes_list", "float_list", "int64_list"):
                try:
                    got[name] = getattr(ex, name)(key)
                except ValueError:
                    pass
            if "count" in got and "bytes_list" in got:
                assert got["count"] == len(got["bytes_list"])


@pytest.fixture(scope="module")
def rlds_template(tmp_path_factory) -> Path:
    """An RLDS/TFDS folder as Open X-Embodiment ships RT-1: 3 episodes of 2-3 steps, 2 shards."""
    rng = np.random.default_rng(0)
    eps = [{"instruction": t, "frames": [formats.frame(rng, (200, 40, 40), 8, 10) for _ in range(n)],
            "rewards": [0] * (n - 1) + [r]} for t, n, r in (("pick coke can", 3, 1), ("open drawer", 2, 0),
                                                             ("place apple", 3, 1))]
    root = tmp_path_factory.mktemp("fuzz-rlds")
    formats.write_rlds(root, eps)
    return root


def example_fields(raw: bytes) -> dict:
    from spom.data.tfrecord import Example

    ex = Example(raw)
    return {k: (ex.bytes_list(k) if ex.kind(k) == "bytes" else
                ex.float_list(k) if ex.kind(k) == "float" else ex.int64_list(k)) for k in ex.keys()}


def mutate_record(data, raw: bytes) -> bytes:
    """An episode with features dropped, retyped, of other lengths, or images / text damaged."""
    fields = example_fields(raw)
    if not fields or data.draw(st.integers(0, 3), label="record bytes") == 0:
        return mutate_bytes(data, raw)
    for _ in range(data.draw(st.integers(1, 3), label="feature edits")):
        key = data.draw(st.sampled_from(sorted(fields)), label="feature")
        op = data.draw(st.sampled_from(["drop", "replace", "image", "shorter", "odd"]), label="feature op")
        if op == "odd":
            return formats.example_bytes(fields) + example_with({key: odd_feature(data)})
        if op == "drop":
            fields.pop(key, None)
        elif op == "replace":
            fields[key] = data.draw(FEATURE_VALUES, label="value")
        elif op == "image" and isinstance(fields.get("steps/observation/image"), list):
            images = list(fields["steps/observation/image"])
            i = data.draw(st.integers(0, len(images) - 1))
            images[i] = mutate_bytes(data, images[i])
            fields["steps/observation/image"] = images
        elif op == "shorter" and key in fields and len(fields[key]) > 1:
            fields[key] = fields[key][:-1]
    return formats.example_bytes(fields)


def mutate_rlds(data, folder: Path) -> None:
    shards = sorted(folder.glob("*.tfrecord-*"))
    for _ in range(data.draw(st.integers(1, 2), label="rlds edits")):
        op = data.draw(st.sampled_from(["record", "record", "shard", "length", "features", "info", "rm",
                                        "rename", "extra"]), label="rlds op")
        shard = data.draw(st.sampled_from(shards), label="shard")
        if not shard.exists() and op in ("record", "shard", "length", "rm", "rename"):
            continue
        if op == "record":
            try:  # (not a shard an earlier edit damaged)
                records = [r for _, r in formats.iter_records(shard)]
                fields = [example_fields(r) for r in records]
            except (SpomError, ValueError):
                continue
            if records:
                i = data.draw(st.integers(0, len(records) - 1), label="record")
                records[i] = mutate_record(data, records[i])
                formats.write_records(shard, records)
        elif op == "shard":
            shard.write_bytes(mutate_bytes(data, shard.read_bytes()))
        elif op == "length":
            shard.write_bytes(reframe(data, shard.read_bytes()))
        elif op in ("features", "info"):
            path = folder / ("features.json" if op == "features" else "dataset_info.json")
            if not path.exists():
                continue
            if data.draw(st.integers(0, 4), label="delete") == 0:
                path.unlink()
            else:
                rewrite_json(data, path)
        elif op == "rm":
            shard.unlink()
        elif op == "rename":
            shard.rename(folder / data.draw(st.sampled_from([
                f"{formats.RT1}-train.tfrecord-00000-of-00003", f"{formats.RT1}-train.tfrecord-00007-of-00002",
                f"{formats.RT1}-test.tfrecord-00000-of-00001", "other-train.tfrecord-00001-of-00002"])))
        elif op == "extra":
            (folder / "sub").mkdir(exist_ok=True)
            (folder / "sub" / shard.name).write_bytes(b"")


@settings(FUZZ, max_examples=600)
@given(st.data())
def test_rlds_folders(rlds_template, data):
    from spom.data.rlds import RLDSSource

    with scratch() as d:
        root = d / "rt1"
        shutil.copytree(rlds_template, root)
        folder = root / formats.RT1 / "0.1.0"
        mutate_rlds(data, folder)
        split = data.draw(st.sampled_from(["train"] * 5 + ["test", "", "*", "train-"]), label="split")
        src = answer(RLDSSource, data.draw(st.sampled_from([root, folder]), label="at"), split)
        event(f"rlds {'opened' if ok(src) else 'refused'}")
        if not ok(src):
            return
        answer(src.describe)
        total = answer(src.total)
        assert not ok(total) or total is None or isinstance(total, int)
        episodes = answer(lambda: list(src.scan()))
        event(f"rlds {'scanned' if ok(episodes) else 'scan refused'}")
        if not ok(episodes):
            return
        for ep in episodes:
            assert isinstance(ep.instruction, str) and ep.instruction.strip() and ep.steps >= 1
            frames = answer(src.frames, ep, sorted({0, ep.steps - 1}))
            assert not ok(frames) or all(isinstance(f, bytes) and f for f in frames)


# --- LeRobot: spom.data.lerobot (meta/info.json, jsonl, parquet, mp4) ---------------------------

CAMERA = "observation.images.image"


@pytest.fixture(scope="module")
def lerobot_templates(tmp_path_factory) -> dict[str, Path]:
    """LeRobot datasets of 2 episodes x 3 frames: v2.1 with frames in the parquet (images),
    v2.1 with mp4s, v3.0, and v2.1 whose success is an episode field."""
    rng = np.random.default_rng(0)
    eps = [{"instruction": t, "frames": [formats.frame(rng, (30, 200, 30), 16, 16) for _ in range(3)],
            "rewards": [0, 0, r]} for t, r in (("pick coke can", 1), ("close the drawer", 0))]
    options = {"images": dict(images_in_parquet=True), "video": {}, "v3": dict(version="v3.0"),
               "episode-success": dict(images_in_parquet=True, reward_column=None, success_field="success")}
    return {kind: formats.write_lerobot(tmp_path_factory.mktemp(f"fuzz-lerobot-{kind}") / "ds", eps, **o)
            for kind, o in options.items()}


def mutate_table(data, table):
    """A parquet table with columns dropped, renamed, retyped (strings, floats, nulls, lists,
    booleans, huge or negative integers), image bytes damaged, or rows cut."""
    import pyarrow as pa

    cols = table.to_pydict()
    for _ in range(data.draw(st.integers(1, 3), label="table edits")):
        if not cols:
            break
        name = data.draw(st.sampled_from(sorted(cols)), label="column")
        n = len(cols[name])
        op = data.draw(st.sampled_from(["drop", "rename", "strings", "floats", "nulls", "lists", "bools", "ints",
                                        "image", "rows"]), label="column op")
        if op == "drop":
            del cols[name]
        elif op == "rename":
            cols[name + "_"] = cols.pop(name)
        elif op == "strings":
            cols[name] = [str(v) for v in cols[name]]
        elif op == "floats":
            cols[name] = data.draw(st.lists(st.floats(), min_size=n, max_size=n), label="floats")
        elif op == "nulls":
            cols[name] = [None] * n
        elif op == "lists":
            cols[name] = [[v, v] if isinstance(v, (int, float)) else [str(v)] for v in cols[name]]
        elif op == "bools":
            cols[name] = data.draw(st.lists(st.booleans(), min_size=n, max_size=n), label="bools")
        elif op == "ints":
            cols[name] = data.draw(st.lists(st.sampled_from([-1, 0, 2, 7, 2**62, -2**63, 999]), min_size=n,
                                            max_size=n), label="ints")
        elif op == "image" and n and isinstance(cols[name][0], dict) and "bytes" in cols[name][0]:
            i = data.draw(st.integers(0, n - 1))
            cell = cols[name][i]
            cols[name][i] = {**cell, "bytes": mutate_bytes(data, cell["bytes"] or b"")}
        elif op == "rows":
            k = data.draw(st.integers(0, n))
            cols = {c: v[:k] for c, v in cols.items()}
    try:
        return pa.table(cols)
    except (pa.ArrowException, ValueError, TypeError, OverflowError):  # not a table pyarrow makes
        return table


def mutate_lerobot(data, root: Path) -> None:
    import pyarrow.parquet as pq

    files = sorted(p for p in root.rglob("*") if p.is_file())
    for _ in range(data.draw(st.integers(1, 2), label="lerobot edits")):
        op = data.draw(st.sampled_from(["info", "info", "jsonl", "table", "table", "bytes", "rm"]), label="lerobot op")
        if op == "info":
            if (root / "meta/info.json").exists():
                rewrite_json(data, root / "meta/info.json")
            continue
        if op == "jsonl":
            choices = [p for p in files if p.suffix == ".jsonl" and p.exists()]
        elif op == "table":
            choices = [p for p in files if p.suffix == ".parquet" and p.exists()]
        else:
            choices = [p for p in files if p.exists()]
        if not choices:
            continue
        path = data.draw(st.sampled_from(choices), label="file")
        if op == "jsonl":
            try:
                lines = [json.loads(line) for line in path.read_text().splitlines()]
            except (ValueError, RecursionError):  # damaged by an earlier edit
                lines = []
            if lines and data.draw(st.booleans(), label="as json"):
                i = data.draw(st.integers(0, len(lines) - 1), label="line")
                lines[i] = mutate_json(data, lines[i])
                path.write_text("".join(json.dumps(line) + "\n" for line in lines))
            else:
                path.write_bytes(mutate_bytes(data, path.read_bytes()))
        elif op == "table":
            try:
                table = pq.read_table(path)
            except Exception:  # damaged by an earlier edit
                continue
            pq.write_table(mutate_table(data, table), path)
        elif op == "bytes":
            path.write_bytes(mutate_bytes(data, path.read_bytes()))
        else:
            path.unlink()


@settings(FUZZ, max_examples=600)
@given(st.sampled_from(["images", "images", "video", "v3", "episode-success"]), st.data())
def test_lerobot_datasets(lerobot_templates, kind, data):
    from spom.data.lerobot import LeRobotSource

    with scratch() as d:
        root = d / "ds"
        shutil.copytree(lerobot_templates[kind], root)
        mutate_lerobot(data, root)
        camera = data.draw(st.sampled_from([CAMERA] * 4 + ["observation.state", "timestamp", "nope"]), label="camera")
        success = data.draw(st.sampled_from([None] * 4 + ["next.reward", "success", "next.done", "episode_index",
                                                          "tasks", "length", "junk"]), label="success")
        src = answer(LeRobotSource, root, camera, success)
        event(f"lerobot {'opened' if ok(src) else 'refused'}")
        if not ok(src):
            return
        answer(src.describe)
        answer(src.total)
        episodes = answer(lambda: list(src.scan()))
        event(f"lerobot {'scanned' if ok(episodes) else 'scan refused'}")
        if not ok(episodes):
            return
        for ep in episodes:
            assert isinstance(ep.instruction, str) and ep.label in (True, False) and ep.steps >= 1
            frames = answer(src.frames, ep, sorted({0, ep.steps - 1}))
            assert not ok(frames) or len(frames) == len({0, ep.steps - 1})


# --- checkpoints: spom.model.pretrained.read_config, LambdaRepformer.from_pretrained, spom.load ----

# Sizes as large as torch refuses (2**63) or would take minutes and gigabytes to build (10**6
# layers): the weights' shapes refuse them first.
CKPT_LEAF = (st.none() | st.booleans() | st.integers(-3, 64) | st.floats() | TEXT
             | st.sampled_from(["sr", "ar", "nr", "language", "efficientnet-lite0:grid", "minilm-l6:tokens", "cross",
                                "self", "after_only", "instruction_only", "spom-checkpoint", 1, 2, 0.5,
                                10**6, 2**20, 2**31, 2**62, 2**63, 2**64]))
CKPT_JSON = st.recursive(CKPT_LEAF, lambda c: st.lists(c, max_size=3) | st.dictionaries(TEXT, c, max_size=3),
                         max_leaves=6)
# Where a config is mutated: mostly what rebuilds the model and what predictions read.
CKPT_PARTS = [(), ("format",), ("format_version",), ("preset",), ("preset", "decoder"), ("preset", "representation"),
              ("preset", "train"), ("layout",), ("layout", "image"), ("layout", "image", 0), ("layout", "text"),
              ("layout", "grid_pool"), ("layout", "fine_tuned"), ("temperature",), ("validation",),
              ("validation", "p_success"), ("validation", "label"), ("backbones",), ("stream_confirm",)]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A real checkpoint, trained once for this module (a few seconds)."""
    from conftest import tiny_preset, write_synthetic
    from spom.data.layout import read_dataset
    from spom.experiment import train_run

    root = tmp_path_factory.mktemp("fuzz-ckpt")
    ds = read_dataset(write_synthetic(root / "data", counts=(("train", 8), ("valid", 4), ("test", 4))))
    train_run(ds, root / "run", tiny_preset(epochs=1), seeds=(0,), cache_dir=root / "cache", progress=False)
    return root / "run" / "checkpoint"


def mutate_config(data, config: dict) -> bytes:
    if data.draw(st.integers(0, 4), label="config bytes") == 0:
        return mutate_bytes(data, json.dumps(config).encode())
    config = copy.deepcopy(config)
    for _ in range(data.draw(st.integers(1, 2), label="config edits")):
        part = data.draw(st.sampled_from(CKPT_PARTS), label="part")
        try:
            parent = _get(config, part[:-1])
            old = parent[part[-1]] if part else config
        except (KeyError, IndexError, TypeError):  # an earlier edit removed it
            continue
        new = mutate_json(data, old, CKPT_JSON, most=2) if data.draw(st.integers(0, 3)) else data.draw(CKPT_JSON)
        if part:
            parent[part[-1]] = new
        else:
            config = new
    return json.dumps(config).encode()


@settings(FUZZ, max_examples=300)
@given(st.data())
def test_checkpoint_configs(checkpoint, data):
    from spom.model.pretrained import read_config
    from spom.model.repformer import LambdaRepformer
    from spom.operating import STANDARD, choose
    from spom.predict import Predictor

    config = json.loads((checkpoint / "config.json").read_text())
    with scratch() as d:
        folder = d / "checkpoint"
        shutil.copytree(checkpoint, folder)
        (folder / "config.json").write_bytes(mutate_config(data, config))
        if data.draw(st.integers(0, 5), label="weights damaged") == 0:
            (folder / "model.safetensors").write_bytes(mutate_bytes(data, (folder / "model.safetensors").read_bytes()))
        read = answer(read_config, folder)
        model = answer(LambdaRepformer.from_pretrained, folder)
        event(f"checkpoint {'loaded' if ok(model) else 'refused'}")
        assert ok(read) or not ok(model)  # a config read_config refuses never loads
        if not ok(model):
            return
        v = model.config.get("validation")
        if isinstance(v, dict):  # what Predictor.use reads
            for spec in STANDARD:
                answer(choose, spec, v.get("label"), v.get("p_success"))
        predictor = answer(Predictor.load, folder, "cpu")
        assert not ok(predictor) or 0.0 <= predictor.threshold <= 1.0 + 1e-9


def with_config(checkpoint, tmp_path, edit) -> Path:
    folder = shutil.copytree(checkpoint, tmp_path / "checkpoint")
    config = json.loads((folder / "config.json").read_text())
    edit(config)
    (folder / "config.json").write_text(json.dumps(config))
    return folder


def _set(path, value):
    def edit(config):
        _get(config, path[:-1])[path[-1]] = value
    return edit


@pytest.mark.parametrize("path", [("layout", "image", 0, "dim"), ("layout", "text", 0, "tokens"),
                                  ("preset", "decoder", "ff"), ("preset", "decoder", "d_model")])
@pytest.mark.parametrize("size", [2**63, 2**20])
def test_checkpoint_width_beyond_torch_or_the_weights(checkpoint, tmp_path, path, size):
    # (2**63 escaped as TypeError / RuntimeError while the model was built, before the weights
    # were compared; 2**20 was built, gigabytes, before the weights were found to differ)
    from spom.model.repformer import LambdaRepformer

    if path[-1] == "d_model" and size == 2**63:  # (n_heads must divide it)
        size = 2**62
    folder = with_config(checkpoint, tmp_path, _set(path, size))
    where = "config.json: describes a model torch cannot build" if size > 2**20 else \
        "model.safetensors: weights do not match the checkpoint config .* has shape"
    with time_limit(10), pytest.raises(SpomError, match=where):
        LambdaRepformer.from_pretrained(folder)


@pytest.mark.parametrize("field", ["enc_layers", "dec_layers"])
@pytest.mark.parametrize("attention", ["cross", "self"])
def test_checkpoint_layer_count_is_checked_before_building(checkpoint, tmp_path, field, attention):
    # (10**6 layers were built, minutes and gigabytes, before the weights said there was one)
    from spom.model.repformer import LambdaRepformer

    def edit(config):
        config["preset"]["decoder"].update({field: 10**6, "attention": attention})

    folder = with_config(checkpoint, tmp_path, edit)
    with time_limit(3), pytest.raises(SpomError, match=f"config.json: field 'decoder.{field}' is 1000000, "
                                                       "but model.safetensors holds 1 layers at most"):
        LambdaRepformer.from_pretrained(folder)


def test_checkpoint_with_one_layer_more_than_its_weights(checkpoint, tmp_path):
    from spom.model.repformer import LambdaRepformer

    folder = with_config(checkpoint, tmp_path, _set(("preset", "decoder", "attention"), "self"))
    with pytest.raises(SpomError, match="model.safetensors: weights do not match the checkpoint config "
                                        r"\(\d+ tensor\(s\) missing"):
        LambdaRepformer.from_pretrained(folder)


@pytest.mark.parametrize("edit", ["validation", "backbones", "temperature"])
def test_load_with_malformed_validation_backbones_or_temperature(checkpoint, tmp_path, edit):
    from spom.predict import Predictor

    value = {"validation": [0.5], "backbones": ["efficientnet-lite0"], "temperature": "warm"}[edit]
    folder = with_config(checkpoint, tmp_path, _set((edit,), value))
    with pytest.raises(SpomError, match=edit):
        Predictor.load(folder, "cpu")


@pytest.mark.parametrize("train", [[], None, "adam", 1])
def test_format_1_checkpoint_with_malformed_train(checkpoint, tmp_path, train):
    # (raised AttributeError: .get('unfreeze') of a list or None)
    from spom.model.repformer import LambdaRepformer

    def edit(config):
        config.update(format_version=1, image_shapes={}, text_shapes={})
        config["preset"]["train"] = train

    with pytest.raises(SpomError, match=r"config.json: field 'preset.train' must be an object"):
        LambdaRepformer.from_pretrained(with_config(checkpoint, tmp_path, edit))


@pytest.mark.parametrize("section", ["decoder", "representation", "train"])
def test_preset_section_that_is_not_an_object(checkpoint, tmp_path, section):
    from spom.predict import Predictor

    folder = with_config(checkpoint, tmp_path, _set(("preset", section), ["x"]))
    with pytest.raises(SpomError, match=f"field 'preset.{section}' must be an object"):
        Predictor.load(folder, "cpu")
