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


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One feature cache for the training runs here: features are computed once."""
    return tmp_path_factory.mktemp("faults-cache")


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


def test_training_that_diverges_says_so(synthetic_dataset, tmp_path, cache):
    import dataclasses

    from conftest import tiny_preset
    from spom.data.layout import read_dataset
    from spom.experiment import train_run

    preset = tiny_preset(2)
    preset = dataclasses.replace(preset, train=dataclasses.replace(preset.train, lr=1e30))
    with pytest.raises(SpomError, match=r"training diverged .* lower train.lr") as e:
        train_run(read_dataset(synthetic_dataset), tmp_path / "run", preset, cache_dir=cache, progress=False)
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


# ---- 3. a full disk ------------------------------------------------------------------------------

def _full_disk_at(monkeypatch, bigger_than: int = 0):
    """fsync fails as on a full disk (delayed allocation reports it there) for files larger
    than `bigger_than` bytes."""
    import errno
    import os
    import stat

    real = os.fsync

    def fsync(fd):
        st = os.fstat(fd)
        if stat.S_ISREG(st.st_mode) and st.st_size > bigger_than:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)


def _leftovers(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob(".*"))


def test_a_full_disk_is_one_line_naming_the_file_and_the_old_file_stays(tmp_path, monkeypatch):
    from spom.atomic import atomic_write_json

    path = tmp_path / "report.json"
    atomic_write_json(path, {"old": True})
    _full_disk_at(monkeypatch)
    with pytest.raises(SpomError, match=f"no space left on device writing {path}$"):
        atomic_write_json(path, {"new": True})
    assert json.loads(path.read_text()) == {"old": True} and _leftovers(tmp_path) == []


def test_train_on_a_full_disk_says_so_and_leaves_no_temp_folders(synthetic_dataset, trained_run, tmp_path, cache,
                                                                  monkeypatch, capsys):
    from conftest import preset_file, tiny_preset

    out = tmp_path / "run"
    old = out / "seed0" / "checkpoint"
    shutil.copytree(trained_run / "checkpoint", old)  # an earlier run's, in the same folder
    before = (old / "model.safetensors").read_bytes()
    _full_disk_at(monkeypatch, bigger_than=100_000)  # the weights do not fit
    code, _, err = run(capsys, "train", "--data", synthetic_dataset, "--out", out, "--cache", cache,
                       "--preset", preset_file(tmp_path, tiny_preset(1)), "--device", "cpu")
    assert code == 2 and err.strip() == f"spom: error: no space left on device writing {old}"
    assert (old / "model.safetensors").read_bytes() == before
    assert _leftovers(out) == []


def test_copy_dir_on_a_full_disk_leaves_no_temp_folder(trained_run, tmp_path, monkeypatch):
    from spom.atomic import copy_dir

    _full_disk_at(monkeypatch, bigger_than=100_000)
    with pytest.raises(SpomError, match=f"no space left on device writing {tmp_path / 'checkpoint'}$"):
        copy_dir(trained_run / "checkpoint", tmp_path / "checkpoint")
    assert list(tmp_path.iterdir()) == []


def test_the_epoch_log_on_a_full_disk_is_one_line(synthetic_dataset, tmp_path, cache, monkeypatch):
    import errno

    from conftest import tiny_preset
    from spom import runlog
    from spom.data.layout import read_dataset
    from spom.experiment import train_run

    def writer(self, model, seed):
        def write(record):
            raise OSError(errno.EDQUOT, "Disk quota exceeded")
        return write

    monkeypatch.setattr(runlog.EpochLog, "writer", writer)
    with pytest.raises(SpomError, match=f"disk quota exceeded writing {tmp_path / 'run' / 'metrics.jsonl'}$"):
        train_run(read_dataset(synthetic_dataset), tmp_path / "run", tiny_preset(1), cache_dir=cache, progress=False)


def _tmpfs_shell():
    """A command prefix that runs a shell in its own mount namespace (unprivileged: a user
    namespace too), where a small tmpfs can be mounted; None where the system allows neither."""
    import subprocess

    for prefix in (["unshare", "-rm"], ["unshare", "-m"]):
        try:
            probe = subprocess.run(prefix + ["sh", "-c", "mount -t tmpfs -o size=16k tmpfs /mnt"],
                                   capture_output=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return None
        if probe.returncode == 0:
            return prefix
    return None


def test_train_onto_a_really_full_tmpfs(synthetic_dataset, tmp_path, cache):
    """The same as above on a real full file system: errors raised by the OS where they are."""
    import os
    import subprocess
    import sys

    from conftest import preset_file, tiny_preset

    prefix = _tmpfs_shell()
    if prefix is None:
        pytest.skip("no mount namespace here to mount a small tmpfs in")
    out = tmp_path / "full"
    out.mkdir()
    cmd = [sys.executable, "-m", "spom.cli", "train", "--data", str(synthetic_dataset), "--out", str(out / "run"),
           "--cache", str(cache), "--preset", preset_file(tmp_path, tiny_preset(1)), "--device", "cpu"]
    # the temp files and folders left on the tmpfs are listed before it goes with the namespace
    script = f'mount -t tmpfs -o size=128k tmpfs "{out}" || exit 99; "$@"; rc=$?; echo LEFT:; find "{out}" -name ".*"; exit $rc'
    got = subprocess.run(prefix + ["sh", "-c", script, "sh", *cmd], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "SPOM_THREADS": "1"})
    assert got.returncode == 2, got.stderr[-2000:]
    assert got.stderr.strip().splitlines() == \
        [f"spom: error: no space left on device writing {out / 'run' / 'seed0' / 'checkpoint'}"]
    assert got.stdout.split("LEFT:")[-1].strip() == ""
