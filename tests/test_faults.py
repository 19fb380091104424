"""Faults a user meets: a checkpoint with impossible numbers, a crash in the middle of a write, a
full disk, a broken cache, a killed build, a checkpoint naming code to run. Nothing is lost,
nothing is left half-written, and the user reads one line, never a traceback."""

import json
import math
import shutil

import pytest

import spom
from conftest import run
from spom.errors import SpomError


# ---- 1. a checkpoint's numbers -----------------------------------------------------------------

def _bad_checkpoint(trained_run, tmp_path, edit):
    bad = tmp_path / "ck"
    shutil.copytree(trained_run / "checkpoint", bad)
    cfg = json.loads((bad / "config.json").read_text())
    edit(cfg)
    (bad / "config.json").write_text(json.dumps(cfg))  # json.dumps writes NaN as Python reads it
    return bad


def _set(path, value):
    def edit(cfg):
        *parents, last = path
        for p in parents:
            cfg = cfg[p]
        cfg[last] = value
    return edit


CALIBRATION = [
    (("temperature",), 0, "temperature"),
    (("temperature",), -1.0, "temperature"),
    (("temperature",), math.nan, "temperature"),
    (("temperature",), "1", "temperature"),
    (("threshold",), 5, "threshold"),
    (("operating_points", "accuracy", "threshold"), 5, "operating_points.accuracy.threshold"),
    (("operating_points", "conformal:0.1", "failure_at_most"), -0.5, "operating_points.conformal:0.1.failure_at_most"),
    (("operating_points",), [], "operating_points"),
    (("validation", "p_success", 0), 5.0, "validation.p_success"),
    (("validation", "p_success", 0), None, "validation.p_success"),
    (("validation", "label", 0), "yes", "validation.label"),
    (("validation", "label"), [True], "validation"),  # not as many labels as scores
    (("validation",), "scores", "validation"),
    (("stream_confirm",), 0, "stream_confirm"),
    (("stream_confirm",), "two", "stream_confirm"),
]


@pytest.mark.parametrize("path, value, field", CALIBRATION, ids=lambda v: repr(v)[:30])
def test_a_checkpoint_with_impossible_calibration_is_refused_naming_the_field(trained_run, tmp_path, path,
                                                                             value, field):
    bad = _bad_checkpoint(trained_run, tmp_path, _set(path, value))
    with pytest.raises(SpomError) as e:
        spom.load(bad, device="cpu")
    msg = str(e.value)
    assert "config.json" in msg and repr(field) in msg and "\n" not in msg


@pytest.mark.parametrize("field, value, words", [("n_heads", 3, "must divide d_model"),
                                                 ("d_model", "32", "integer"),
                                                 ("dropout", 2, "[0, 1)")])
def test_a_checkpoint_with_impossible_decoder_is_refused_in_one_line(trained_run, tmp_path, field, value, words):
    bad = _bad_checkpoint(trained_run, tmp_path, _set(("preset", "decoder", field), value))
    with pytest.raises(SpomError) as e:
        spom.load(bad, device="cpu")
    msg = str(e.value)
    assert "config.json" in msg and f"decoder.{field}" in msg and words in msg and "\n" not in msg


def test_cli_predict_with_temperature_zero_says_so_instead_of_printing_nan(trained_run, test_episode, tmp_path,
                                                                           capsys):
    bad = _bad_checkpoint(trained_run, tmp_path, _set(("temperature",), 0))
    code, out, err = run(capsys, "predict", "--checkpoint", bad, "--instruction", test_episode.instruction,
                         "--before", test_episode.before, "--after", test_episode.after, "--json",
                         "--device", "cpu")
    assert code == 2 and out == "" and "NaN" not in out
    assert err.startswith("spom: error: ") and "config.json" in err and "'temperature'" in err
    assert len(err.strip().splitlines()) == 1


def test_json_is_never_written_with_nan(tmp_path):
    from spom.atomic import atomic_write_json

    path = tmp_path / "report.json"
    with pytest.raises(SpomError) as e:
        atomic_write_json(path, {"metrics": {"auroc": math.nan}})
    assert str(path) in str(e.value) and "metrics.auroc" in str(e.value)
    assert not path.exists() and list(tmp_path.iterdir()) == []


def test_training_that_diverges_says_so(synthetic_dataset, tmp_path):
    import dataclasses

    from conftest import tiny_preset
    from spom.data.layout import read_dataset
    from spom.experiment import train_run

    preset = tiny_preset(2)
    preset = dataclasses.replace(preset, train=dataclasses.replace(preset.train, lr=1e30))
    with pytest.raises(SpomError, match=r"training diverged .* lower train.lr") as e:
        train_run(read_dataset(synthetic_dataset), tmp_path / "run", preset, cache_dir=tmp_path / "cache",
                  progress=False)
    assert "\n" not in str(e.value)


# ---- 2. a crash in the middle of a write --------------------------------------------------------

def _folder(path, text):
    path.mkdir(parents=True)
    (path / "config.json").write_text(text)
    return path


def test_a_kill_while_a_folder_is_replaced_keeps_the_old_one_and_the_next_call_cleans_up(tmp_path):
    import subprocess
    import sys

    from spom.atomic import replace_dir
    from spom.model.pretrained import resolve

    final = _folder(tmp_path / "checkpoint", "old")
    new = _folder(tmp_path / ".checkpoint.new", "new")
    # Killed (no handler runs) just before the new folder is renamed into place.
    code = ("import os\n"
            "from spom.atomic import replace_dir\n"
            "real = os.rename\n"
            "def rename(src, dst, **kw):\n"
            f"    if os.fspath(src) == {str(new)!r}:\n"
            "        os._exit(9)\n"
            "    return real(src, dst, **kw)\n"
            "os.rename = rename\n"
            f"replace_dir({str(new)!r}, {str(final)!r})\n")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 9
    kept = [p for p in tmp_path.iterdir() if (p / "config.json").is_file() and (p / "config.json").read_text() == "old"]
    assert kept, "the old folder was deleted before the new one was in place"
    assert not final.exists()
    with pytest.raises(SpomError, match="checkpoint not found"):  # what is left aside is not the checkpoint
        resolve(final)
    replace_dir(_folder(tmp_path / ".checkpoint.again", "again"), final)
    assert (final / "config.json").read_text() == "again"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".checkpoint.new", "checkpoint"]


def test_a_failed_rename_puts_the_old_folder_back(tmp_path, monkeypatch):
    import errno
    import os

    from spom.atomic import replace_dir

    final = _folder(tmp_path / "checkpoint", "old")
    new = _folder(tmp_path / ".checkpoint.new", "new")
    real = os.rename

    def rename(src, dst, **kw):
        if os.fspath(src) == str(new):
            raise OSError(errno.EXDEV, "Invalid cross-device link")
        return real(src, dst, **kw)

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(OSError):
        replace_dir(new, final)
    assert (final / "config.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".checkpoint.new", "checkpoint"]


def _disk_events(monkeypatch):
    """fsync and rename calls, in order: ("fsync", "file" | "folder"), ("rename",)."""
    import os
    import stat

    events = []
    real_fsync, real_rename, real_replace = os.fsync, os.rename, os.replace

    def fsync(fd):
        events.append(("fsync", "folder" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file"))
        real_fsync(fd)

    def rename(real):
        def wrapped(src, dst, **kw):
            events.append(("rename",))
            return real(src, dst, **kw)
        return wrapped

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "rename", rename(real_rename))
    monkeypatch.setattr(os, "replace", rename(real_replace))
    return events


def test_atomic_writes_are_on_disk_before_the_rename_and_the_rename_after(tmp_path, monkeypatch):
    from spom.atomic import atomic_write_bytes, replace_dir

    events = _disk_events(monkeypatch)
    atomic_write_bytes(tmp_path / "a.json", b"{}")
    assert events == [("fsync", "file"), ("rename",), ("fsync", "folder")]
    events.clear()
    new = _folder(tmp_path / ".ck.new", "new")
    (new / "sub").mkdir()
    (new / "sub" / "w").write_bytes(b"w")
    replace_dir(new, tmp_path / "ck")
    renamed = events.index(("rename",))
    assert events[:renamed].count(("fsync", "file")) == 2 and ("fsync", "folder") in events[:renamed]
    assert events[renamed + 1:] == [("fsync", "folder")]
