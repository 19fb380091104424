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
