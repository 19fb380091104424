"""spom data augment: augmented training views written as episodes, one draw per episode."""

import json

import numpy as np
import pytest
from conftest import run, tiny_preset, write_synthetic
from PIL import Image

from spom.data import read_dataset
from spom.data.augment import augment_dataset, augmented, draw_augmentation
from spom.data.layout import DatasetWriter
from spom.errors import SpomError


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("src") / "data", counts=(("train", 6), ("valid", 3), ("test", 3)))


def files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def pixels(path):
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=float)


def test_every_training_episode_gets_its_views_and_the_rest_is_unchanged(source, tmp_path):
    out = augment_dataset(source, tmp_path / "aug", views=2, progress=False)
    src, aug = read_dataset(source), read_dataset(out, strict=True)
    for split in ("valid", "test"):
        assert [e.id for e in aug.split(split)] == [e.id for e in src.split(split)]
    views = [e for e in aug.split("train") if "augmented_from" in e.extra]
    assert len(views) == 12 and len(aug.split("train")) == 18
    draws = set()
    for v in views:
        orig = next(e for e in src.split("train") if e.id == v.extra["augmented_from"])
        assert v.id.startswith(f"{orig.id}-aug") and (v.instruction, v.label, v.task) == (orig.instruction, orig.label,
                                                                                           orig.task)
        assert pixels(v.before).shape == pixels(orig.before).shape
        assert np.abs(pixels(v.before) - pixels(orig.before)).mean() > 2  # seen otherwise
        draws.add(json.dumps(v.extra["augmentation"], sort_keys=True))
    assert len(draws) == 12  # every view its own draw
    for e in src.all_episodes():  # the originals byte for byte
        a = next(x for x in aug.all_episodes() if x.id == e.id)
        assert a.before.read_bytes() == e.before.read_bytes() and a.after.read_bytes() == e.after.read_bytes()


def test_before_and_after_of_a_view_share_one_draw(tmp_path):
    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (40, 40, 3), dtype=np.uint8)
    with DatasetWriter(tmp_path / "same") as w:  # before == after: a shared draw keeps them equal
        for i in range(3):
            w.write(f"episode{i}", "train", "open the drawer", img, img, True, {"task": "drawer-open"})
    aug = read_dataset(augment_dataset(tmp_path / "same", tmp_path / "aug", views=2, progress=False))
    for v in (e for e in aug.split("train") if "augmented_from" in e.extra):
        assert np.array_equal(pixels(v.before), pixels(v.after))
    a = draw_augmentation(np.random.default_rng(0))
    assert np.array_equal(augmented(img, a), augmented(img, a))
    assert not np.array_equal(augmented(img, a), augmented(img, draw_augmentation(np.random.default_rng(1))))


def test_same_seed_same_bytes_a_rerun_finishes_and_other_options_are_refused(source, tmp_path):
    one = augment_dataset(source, tmp_path / "one", views=2, progress=False)
    two = tmp_path / "two"
    augment_dataset(source, two, views=2, progress=False)
    info = json.loads((two / "info.json").read_text())  # as if killed before the last views
    for name in [n for n in info if n.endswith("-aug1")][:3]:
        del info[name]
        import shutil

        shutil.rmtree(two / "train" / name)
    (two / "info.json").write_text(json.dumps(info))
    augment_dataset(source, two, views=2, progress=False)
    assert files(one) == files(two)
    with pytest.raises(SpomError, match="holds another augmentation"):
        augment_dataset(source, one, views=3, progress=False)
    with pytest.raises(SpomError, match="--views"):
        augment_dataset(source, tmp_path / "x", views=0, progress=False)
    assert not (tmp_path / "x").exists()


def test_training_on_views_computes_their_features_once(source, tmp_path, capsys):
    from spom.experiment import train_run

    out = augment_dataset(source, tmp_path / "aug", views=1, progress=False)
    cache = tmp_path / "cache"
    train_run(read_dataset(out), tmp_path / "run", tiny_preset(epochs=1), cache_dir=cache, progress=False)
    code, text, _ = run(capsys, "train", "--data", out, "--out", tmp_path / "run2", "--cache", cache, "--epochs", "1")
    assert code == 0 and "0 computed" in text  # the views' features are cached like any image's


def test_cli_names_a_missing_source(tmp_path, capsys):
    code, _, err = run(capsys, "data", "augment", tmp_path / "nowhere", "--out", tmp_path / "aug")
    assert code != 0 and len(err.strip().splitlines()) == 1 and "nowhere" in err
    assert not (tmp_path / "aug").exists()
