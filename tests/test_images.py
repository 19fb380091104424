import io

import numpy as np
import pytest
from PIL import Image

from spom.data.images import load_rgb
from spom.errors import SpomError


def test_modes_are_converted_to_rgb(tmp_path):
    gray = Image.fromarray(np.full((10, 12), 100, np.uint8), "L")
    rgba = Image.fromarray(np.dstack([np.zeros((10, 12, 3), np.uint8), np.zeros((10, 12), np.uint8)]), "RGBA")
    deep = Image.fromarray(np.full((10, 12), 65535, np.uint16))
    for name, img in (("g.png", gray), ("a.png", rgba), ("d.png", deep)):
        img.save(tmp_path / name)
    g = load_rgb(tmp_path / "g.png")
    assert g.shape == (10, 12, 3) and g.dtype == np.uint8 and (g == 100).all()
    assert (load_rgb(tmp_path / "a.png") == 255).all()  # fully transparent → white
    assert (load_rgb(tmp_path / "d.png") == 255).all()  # 16-bit full scale → 255


def test_arrays_and_pil(tmp_path):
    assert load_rgb(np.zeros((5, 7), np.uint16)).shape == (5, 7, 3)
    assert (load_rgb(np.ones((5, 7, 3), np.float32)) == 255).all()
    assert load_rgb(Image.new("P", (3, 4))).shape == (4, 3, 3)
    with pytest.raises(SpomError, match="expected an image array"):
        load_rgb(np.zeros((5, 7, 2), np.uint8))
    with pytest.raises(SpomError, match="NaN"):
        load_rgb(np.full((2, 2, 3), np.nan))


@pytest.mark.parametrize("content,needle", [(None, "not found"), (b"", "is empty"),
                                            (b"\x89PNG garbage", "not a readable image")])
def test_bad_files_name_the_file(tmp_path, content, needle):
    path = tmp_path / "x.png"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(SpomError, match=needle) as e:
        load_rgb(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_truncated_jpeg_is_an_error(tmp_path):
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(tmp_path / "t.jpg")
    data = (tmp_path / "t.jpg").read_bytes()
    (tmp_path / "t.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(SpomError, match="t.jpg: not a readable image"):
        load_rgb(tmp_path / "t.jpg")


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG that claims width x height pixels and holds none: what a decompression bomb's header says."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


def test_images_over_the_pixel_limit_are_refused_before_decoding(tmp_path):
    from spom.data.images import decode_image

    bomb = tmp_path / "bomb.png"
    bomb.write_bytes(_png_header_only(9000, 8000))  # 72 MP, a 57-byte file
    with pytest.raises(SpomError, match=r"bomb.png: image of 9000x8000 pixels is larger than the 64,000,000"):
        load_rgb(bomb)
    with pytest.raises(SpomError, match="after: image of 9000x8000 pixels"):
        decode_image(bomb.read_bytes(), "after")
    bomb.write_bytes(_png_header_only(20000, 20000))  # PIL's own limit refuses it at open
    with pytest.raises(SpomError, match=r"bomb.png: not a readable image .*decompression bomb"):
        load_rgb(bomb)
    small = io.BytesIO()
    Image.new("RGB", (40, 30), (10, 20, 30)).save(small, format="PNG")
    with pytest.raises(SpomError, match="larger than the 1,000-pixel limit"):
        decode_image(small.getvalue(), "frame", max_pixels=1000)
    assert decode_image(small.getvalue(), "frame").shape == (30, 40, 3)


def test_encoded_bytes_load_like_files():
    buf = io.BytesIO()
    Image.new("LA", (8, 6), (100, 128)).save(buf, format="PNG")
    rgb = load_rgb(buf.getvalue())
    assert rgb.shape == (6, 8, 3) and rgb.dtype == np.uint8
    for bad, words in ((b"", "empty image data"), (b"not an image", "not a readable image"),
                       (buf.getvalue()[:40], "not a readable image")):
        with pytest.raises(SpomError, match=words):
            load_rgb(bad, "before")
