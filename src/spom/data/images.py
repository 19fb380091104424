"""Image input: any file, PIL image or array becomes an RGB uint8 array, or a clear error."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from spom.errors import SpomError

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff"}


def is_image_file(path: Path) -> bool:
    """An image's name, on something that is not a folder: a device or a FIFO named 0.jpg counts,
    so that reading it is refused with the reason (check_image_file) rather than passed over."""
    return path.suffix.lower() in IMAGE_SUFFIXES and path.exists() and not path.is_dir()


def _pil_to_rgb(img: Image.Image, name: str) -> np.ndarray:
    if img.width < 1 or img.height < 1:  # (PIL makes such images; no file decodes to one)
        raise SpomError(f"{name}: image of {img.width}x{img.height} pixels has no pixels")
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        # 16-bit (or 32-bit int) grayscale: scale the full range down to 8 bits.
        a = np.asarray(img, dtype=np.float64)
        top = 65535.0 if a.max() > 255 else 255.0
        a = np.clip(a / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.repeat(a[:, :, None], 3, axis=2)
    if img.mode == "F":
        return array_to_rgb(np.asarray(img), name)
    if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
        # Composite transparent pixels on white rather than on arbitrary colour data.
        img = img.convert("RGBA")
        white = Image.new("RGBA", img.size, (255, 255, 255, 255))
        img = Image.alpha_composite(white, img)
    return np.asarray(img.convert("RGB"), dtype=np.uint8).copy()


def array_to_rgb(a: np.ndarray, name: str = "array") -> np.ndarray:
    """HxW, HxWx1, HxWx3 or HxWx4 of uint8, uint16 or float in [0, 1] → HxWx3 uint8."""
    a = np.asarray(a)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or a.shape[0] < 1 or a.shape[1] < 1:
        raise SpomError(f"{name}: expected an image array HxW, HxWx3 or HxWx4, got shape {a.shape}")
    if a.dtype == np.uint16:
        a = (a.astype(np.float64) / 65535.0 * 255.0 + 0.5).astype(np.uint8)
    elif np.issubdtype(a.dtype, np.floating):
        if not np.isfinite(a).all():
            raise SpomError(f"{name}: image array holds NaN or infinite values")
        low, high = float(a.min()), float(a.max())
        if low < 0.0 or high > 1.0:  # clipping 0-255 data would turn the image white
            got = f"max {high}" if high > 1.0 else f"min {low}"
            raise SpomError(f"{name}: float images must be in [0, 1] (got {got}; pass uint8 for 0-255)")
        a = (a * 255.0 + 0.5).astype(np.uint8)
    elif a.dtype != np.uint8:
        raise SpomError(f"{name}: unsupported image dtype {a.dtype}")
    if a.shape[2] == 4:
        alpha = a[:, :, 3:4].astype(np.float64) / 255.0
        a = (a[:, :, :3] * alpha + 255.0 * (1.0 - alpha) + 0.5).astype(np.uint8)
    return np.ascontiguousarray(a)


# Larger images are refused before they are decoded (a 20000x20000 PNG is ~1 MB of file and
# 1.2 GB of pixels): 64 megapixels is beyond any robot camera.
MAX_PIXELS = 64_000_000
# Larger image files are refused before they are opened: no camera frame comes near it.
MAX_FILE_BYTES = 256 * 2**20


def check_image_file(path, name: str | None = None) -> None:
    """SpomError naming the file unless `path` is, after symlinks, a regular file of 1 byte to
    MAX_FILE_BYTES: a device (/dev/zero never ends) or a FIFO (blocks whoever opens it) is
    refused from its stat alone, before anything is read."""
    name = name or str(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise SpomError(f"{name}: image file not found") from None
    except OSError as e:
        raise SpomError(f"{name}: cannot read image file ({e.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise SpomError(f"{name}: is a folder, not an image file")
    if not stat.S_ISREG(st.st_mode):
        raise SpomError(f"{name}: not a regular file")
    if st.st_size == 0:
        raise SpomError(f"{name}: image file is empty")
    if st.st_size > MAX_FILE_BYTES:
        raise SpomError(f"{name}: image file of {st.st_size / 2**20:.0f} MB is larger than the "
                        f"{MAX_FILE_BYTES // 2**20} MB limit")


def decode_image(data: bytes, name: str, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Encoded image bytes (JPEG, PNG, ...) → HxWx3 uint8; the pixel count is checked from the
    header, before decoding. SpomError naming the image otherwise."""
    import io

    if not isinstance(data, (bytes, bytearray, memoryview)) or not len(data):
        raise SpomError(f"{name}: empty image data")
    try:
        with Image.open(io.BytesIO(data)) as img:
            _check_pixels(img, name, max_pixels)
            img.load()
            return _pil_to_rgb(img, name)
    except SpomError:
        raise
    except Exception as e:  # PIL raises many types for corrupt data
        raise SpomError(f"{name}: not a readable image ({type(e).__name__}: {e})") from None


def _check_pixels(img: Image.Image, name: str, max_pixels: int) -> None:
    w, h = img.size
    if w * h > max_pixels:
        raise SpomError(f"{name}: image of {w}x{h} pixels is larger than the {max_pixels:,}-pixel limit")


def load_rgb(image, name: str | None = None) -> np.ndarray:
    """A path, encoded bytes, PIL image or numpy array → HxWx3 uint8. Raises SpomError naming
    the input."""
    if isinstance(image, np.ndarray):
        return array_to_rgb(image, name or "array")
    if isinstance(image, Image.Image):
        try:
            return _pil_to_rgb(image, name or "PIL image")
        except (OSError, SyntaxError, ValueError) as e:  # a lazily opened, truncated file
            raise SpomError(f"{name or 'PIL image'}: not a readable image ({e})") from None
    if isinstance(image, (bytes, bytearray, memoryview)):
        return decode_image(bytes(image), name or "image bytes")
    path = Path(image)
    name = name or str(path)
    check_image_file(path, name)
    try:
        with Image.open(path) as img:
            _check_pixels(img, name, MAX_PIXELS)
            img.load()
            return _pil_to_rgb(img, name)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        raise SpomError(f"{name}: not a readable image ({e})") from None


def image_error(path: Path) -> str | None:
    """None when the image file decodes whole, else why not ("not a regular file", "OSError:
    image file is truncated ..."). A full decode: a truncated JPEG passes PIL's verify()."""
    try:
        check_image_file(path)
        with Image.open(path) as img:
            _check_pixels(img, str(path), MAX_PIXELS)
            img.load()
    except SpomError as e:
        return str(e).removeprefix(f"{path}: ")
    except Exception as e:  # PIL raises many types for corrupt files
        return f"{type(e).__name__}: {e}"
    return None


def check_encoded(data: bytes, name: str) -> bytes:
    """JPEG or PNG bytes that decode (stored as they are), or SpomError naming the image."""
    import io

    try:
        with Image.open(io.BytesIO(data)) as img:
            fmt = img.format
            img.load()
    except Exception as e:  # PIL raises many types for corrupt data
        raise SpomError(f"{name} is not readable ({type(e).__name__})") from None
    if fmt not in ("JPEG", "PNG"):
        raise SpomError(f"{name} is {fmt}, not JPEG or PNG")
    return data


def save_jpeg(rgb: np.ndarray, path: Path, quality: int = 95) -> None:
    """Deterministic JPEG write (same pixels → same bytes)."""
    Image.fromarray(rgb).save(path, format="JPEG", quality=quality)
