"""Faults a user meets: a checkpoint with impossible numbers, a crash in the middle of a write, a
full disk, a broken cache, a killed build, a checkpoint naming code to run. Nothing is lost,
nothing is left half-written, and the user reads one line, never a traceback."""

import dataclasses
import errno
import hashlib
import json
import logging
import math
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import spom
from conftest import preset_file, run, tiny_preset
from spom import runlog
from spom.atomic import atomic_write_bytes, atomic_write_json, copy_dir, replace_dir
from spom.backbones import clip_resnet, create_backbone
from spom.data.layout import read_dataset
from spom.errors import SpomError
from spom.experiment import train_run
from spom.features.cache import FeatureCache, image_key
from spom.features.extract import encode_cached
from spom.model import LambdaRepformer
from spom.model.pretrained import _WRITTEN, resolve
from spom.narration.cache import NarrativeCache, narrate_images
from tiny_models import save_clip_resnet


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
    (("operating_points", "conformal:0.1", "failure_at_most"), -0.5,
     "operating_points.conformal:0.1.failure_at_most"),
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
    assert code == 2 and out == ""  # no "p_success": NaN
    assert err.startswith("spom: error: ") and "config.json" in err and "'temperature'" in err
    assert len(err.strip().splitlines()) == 1


def test_json_is_never_written_with_nan(tmp_path):
    path = tmp_path / "report.json"
    with pytest.raises(SpomError) as e:
        atomic_write_json(path, {"metrics": {"auroc": math.nan}})
    assert str(path) in str(e.value) and "metrics.auroc" in str(e.value)
    assert not path.exists() and list(tmp_path.iterdir()) == []


def test_training_that_diverges_says_so(synthetic_dataset, tmp_path, cache):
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
    kept = [p for p in tmp_path.iterdir() if (p / "config.json").is_file()
            and (p / "config.json").read_text() == "old"]
    assert kept, "the old folder was deleted before the new one was in place"
    assert not final.exists()
    with pytest.raises(SpomError, match="checkpoint not found"):  # what is left aside is not the checkpoint
        resolve(final)
    replace_dir(_folder(tmp_path / ".checkpoint.again", "again"), final)
    assert (final / "config.json").read_text() == "again"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".checkpoint.new", "checkpoint"]


def test_a_failed_rename_puts_the_old_folder_back(tmp_path, monkeypatch):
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


def test_a_checkpoint_save_killed_halfway_is_cleaned_up_by_the_next(trained_run, tmp_path):
    model = LambdaRepformer.from_pretrained(trained_run)
    _folder(tmp_path / ".checkpoint.tmp", "half")  # what a kill while saving leaves
    model.save_pretrained(tmp_path / "checkpoint", model.config["preset"],
                          {k: v for k, v in model.config.items() if k not in _WRITTEN})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint"]
    assert LambdaRepformer.from_pretrained(tmp_path / "checkpoint").config["temperature"] == \
        model.config["temperature"]


def _disk_events(monkeypatch):
    """fsync and rename calls, in order: ("fsync", "file" | "folder"), ("rename",)."""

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
    path = tmp_path / "report.json"
    atomic_write_json(path, {"old": True})
    _full_disk_at(monkeypatch)
    with pytest.raises(SpomError, match=re.escape(f"no space left on device writing {path}") + "$"):
        atomic_write_json(path, {"new": True})
    assert json.loads(path.read_text()) == {"old": True} and _leftovers(tmp_path) == []


def test_train_on_a_full_disk_says_so_and_leaves_no_temp_folders(synthetic_dataset, trained_run, tmp_path, cache,
                                                                  monkeypatch, capsys):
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
    _full_disk_at(monkeypatch, bigger_than=100_000)
    wrote = tmp_path / "checkpoint"
    with pytest.raises(SpomError, match=re.escape(f"no space left on device writing {wrote}") + "$"):
        copy_dir(trained_run / "checkpoint", tmp_path / "checkpoint")
    assert list(tmp_path.iterdir()) == []


def test_the_epoch_log_on_a_full_disk_is_one_line(synthetic_dataset, tmp_path, cache, monkeypatch):
    def writer(self, model, seed):
        def write(record):
            raise OSError(errno.EDQUOT, "Disk quota exceeded")
        return write

    monkeypatch.setattr(runlog.EpochLog, "writer", writer)
    log = tmp_path / "run" / "metrics.jsonl"
    with pytest.raises(SpomError, match=re.escape(f"disk quota exceeded writing {log}") + "$"):
        train_run(read_dataset(synthetic_dataset), tmp_path / "run", tiny_preset(1), cache_dir=cache, progress=False)


def _tensorboard_full(monkeypatch, run_folder):
    """os.write fails as on a full disk for files under RUN/tensorboard/ (the event file's
    records are written with it)."""
    real = os.write
    folder = str(run_folder / "tensorboard") + os.sep

    def write(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").startswith(folder):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(os, "write", write)


def test_the_tensorboard_log_on_a_full_disk_is_one_line_naming_it(synthetic_dataset, tmp_path, cache, monkeypatch,
                                                                    capsys):
    pytest.importorskip("tensorboard")
    out = tmp_path / "run"
    _tensorboard_full(monkeypatch, out)
    code, _, err = run(capsys, "train", "--data", synthetic_dataset, "--out", out, "--cache", cache,
                       "--preset", preset_file(tmp_path, tiny_preset(1)), "--device", "cpu", "--log-to", "tensorboard")
    events = list((out / "tensorboard").glob("events.out.tfevents.*"))
    assert code == 2 and len(events) == 1
    assert err.strip() == f"spom: error: no space left on device writing {events[0]}"


def _tmpfs_shell():
    """A command prefix that runs a shell in its own mount namespace (unprivileged: a user
    namespace too), where a small tmpfs can be mounted; None where the system allows neither."""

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


    prefix = _tmpfs_shell()
    if prefix is None:
        pytest.skip("no mount namespace here to mount a small tmpfs in")
    out = tmp_path / "full"
    out.mkdir()
    cmd = [sys.executable, "-m", "spom.cli", "train", "--data", str(synthetic_dataset), "--out", str(out / "run"),
           "--cache", str(cache), "--preset", preset_file(tmp_path, tiny_preset(1)), "--device", "cpu"]
    # the temp files and folders left on the tmpfs are listed before it goes with the namespace
    script = (f'mount -t tmpfs -o size=128k tmpfs "{out}" || exit 99; '
              f'"$@"; rc=$?; echo LEFT:; find "{out}" -name ".*"; exit $rc')
    got = subprocess.run(prefix + ["sh", "-c", script, "sh", *cmd], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "SPOM_THREADS": "1"})
    assert got.returncode == 2, got.stderr[-2000:]
    assert got.stderr.strip().splitlines() == \
        [f"spom: error: no space left on device writing {out / 'run' / 'seed0' / 'checkpoint'}"]
    assert got.stdout.split("LEFT:")[-1].strip() == ""


def test_the_tensorboard_log_on_a_really_full_tmpfs(synthetic_dataset, tmp_path, cache):
    """RUN/tensorboard/ a full tmpfs, the rest of the run on the real disk: one line naming the
    event file (torch's SummaryWriter printed its writer thread's traceback, then an error naming
    metrics.jsonl)."""
    pytest.importorskip("tensorboard")
    prefix = _tmpfs_shell()
    if prefix is None:
        pytest.skip("no mount namespace here to mount a small tmpfs in")
    tb = tmp_path / "run" / "tensorboard"
    tb.mkdir(parents=True)
    cmd = [sys.executable, "-m", "spom.cli", "train", "--data", str(synthetic_dataset), "--out", str(tmp_path / "run"),
           "--cache", str(cache), "--preset", preset_file(tmp_path, tiny_preset(1)), "--device", "cpu",
           "--log-to", "tensorboard"]
    script = (f'mount -t tmpfs -o size=4k tmpfs "{tb}" || exit 99; head -c 8192 /dev/zero > "{tb}/filler" 2>/dev/null; '
              f'"$@"; rc=$?; echo EVENTS:; ls "{tb}"; exit $rc')
    got = subprocess.run(prefix + ["sh", "-c", script, "sh", *cmd], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "SPOM_THREADS": "1"})
    assert got.returncode == 2, got.stderr[-2000:]
    events = [name for name in got.stdout.split("EVENTS:")[-1].split() if name.startswith("events.out.tfevents.")]
    assert len(events) == 1
    assert got.stderr.strip().splitlines() == [f"spom: error: no space left on device writing {tb / events[0]}"]


# ---- 4. the cache is an optimisation -------------------------------------------------------------

def _images(folder, n):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    paths = []
    for i in range(n):
        paths.append(folder / f"{i}.png")
        Image.fromarray(rng.integers(0, 255, (40 + i, 50, 3), dtype=np.uint8)).save(paths[-1])
    return paths


@pytest.fixture(scope="module")
def effnet():
    return create_backbone("efficientnet-lite0")


@pytest.mark.parametrize("damage", ["shape", "names", "folder"])
def test_a_cache_entry_not_of_the_backbones_outputs_is_recomputed(tmp_path, effnet, damage):
    paths = _images(tmp_path / "img", 2)
    ref = encode_cached(effnet, paths, FeatureCache(tmp_path / "cache"), progress=False)
    cache = FeatureCache(tmp_path / "cache")
    key = image_key(paths[0])
    if damage == "shape":  # a valid entry, with another backbone's widths
        cache.put(effnet.id, key, {"pooled": np.zeros((1, 512), np.float16), "grid": ref[0]["grid"]})
    elif damage == "names":
        cache.put(effnet.id, key, {"pooled": ref[0]["pooled"], "features": ref[0]["grid"]})
    else:
        entry = cache._path(effnet.id, key)
        entry.unlink()
        (entry / "x").mkdir(parents=True)
    again = encode_cached(effnet, paths, cache, progress=False)
    assert cache.stats == {"hits": 1, "misses": 0, "corrupt": 1, "reused": 0}
    for a, b in zip(ref, again):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    third = FeatureCache(tmp_path / "cache")  # the entry was overwritten with the right one
    encode_cached(effnet, paths, third, progress=False)
    assert third.stats == {"hits": 2, "misses": 0, "corrupt": 0, "reused": 0}


def _unwritable_below(monkeypatch, root, err):
    """Creating any file below `root` fails with errno `err` (a full or read-only cache)."""

    real = tempfile.mkstemp

    def mkstemp(*args, dir=None, **kw):
        if dir is not None and Path(root) in (Path(dir), *Path(dir).parents):
            raise OSError(err, os.strerror(err))
        return real(*args, dir=dir, **kw)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)


@pytest.mark.parametrize("err", ["ENOSPC", "EROFS"])
def test_eval_goes_on_when_the_cache_cannot_be_written(trained_run, synthetic_dataset, tmp_path, monkeypatch, capsys,
                                                       err):
    cache, report = tmp_path / "cache", tmp_path / "report.json"
    _unwritable_below(monkeypatch, cache, getattr(errno, err))
    code, out, _ = run(capsys, "eval", "--checkpoint", trained_run, "--data", synthetic_dataset, "--cache", cache,
                       "--report", report, "--device", "cpu")
    assert code == 0 and json.loads(report.read_text())["n"] == 8
    warnings = [line for line in out.splitlines() if "cache" in line and "warning" in line]
    assert len(warnings) == 1 and str(cache) in warnings[0], out  # once per run, naming the cache


def test_eval_with_a_read_only_cache_on_a_real_read_only_mount(trained_run, synthetic_dataset, tmp_path):
    prefix = _tmpfs_shell()
    if prefix is None:
        pytest.skip("no mount namespace here to mount a read-only tmpfs in")
    cache, report = tmp_path / "cache", tmp_path / "report.json"
    cache.mkdir()
    cmd = [sys.executable, "-m", "spom.cli", "eval", "--checkpoint", str(trained_run), "--data",
           str(synthetic_dataset), "--cache", str(cache), "--report", str(report), "--device", "cpu"]
    got = subprocess.run(prefix + ["sh", "-c", f'mount -t tmpfs -o ro tmpfs "{cache}" || exit 99; exec "$@"', "sh",
                                   *cmd], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "SPOM_THREADS": "1"})
    assert got.returncode == 0, got.stderr[-2000:]
    assert json.loads(report.read_text())["n"] == 8
    assert sum("read-only file system" in line for line in got.stdout.splitlines()) == 1


def test_eval_onto_a_full_disk_is_one_line(trained_run, synthetic_dataset, tmp_path, cache, monkeypatch, capsys):
    report = tmp_path / "out" / "report.json"
    _full_disk_at(monkeypatch)
    code, _, err = run(capsys, "eval", "--checkpoint", trained_run, "--data", synthetic_dataset, "--cache", cache,
                       "--report", report, "--device", "cpu")
    assert code == 2 and err.strip() == f"spom: error: no space left on device writing {report}"
    assert list((tmp_path / "out").iterdir()) == []




class _Echo:
    """A narrator that answers at once, counting its calls."""

    id = "echo"
    concurrent = False

    def __init__(self):
        self.calls = 0

    def check(self):
        pass

    def describe(self, image, prompt):
        self.calls += 1
        return "in the image, the drawer is open."


def test_a_narrative_cache_entry_that_is_a_folder_is_asked_again(tmp_path):
    images = _images(tmp_path / "img", 2)
    cache = NarrativeCache(tmp_path / "narratives")
    narrate_images(_Echo(), images, ["open the drawer"] * 2, cache, progress=False)
    entry = sorted((tmp_path / "narratives").rglob("*.json"))[0]
    entry.unlink()
    (entry / "x").mkdir(parents=True)
    echo = _Echo()
    done = narrate_images(echo, images, ["open the drawer"] * 2, cache, progress=False)
    assert echo.calls == 1 and done.counts == {"narrated": 1, "cached": 1, "failed": 0}
    assert entry.is_file()


def test_narration_goes_on_when_its_cache_cannot_be_written(tmp_path, monkeypatch):


    images = _images(tmp_path / "img", 3)
    _unwritable_below(monkeypatch, tmp_path / "narratives", errno.ENOSPC)
    warned = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = lambda record: warned.append(record.getMessage())
    logging.getLogger("spom").addHandler(handler)  # the spom logger's own: the CLI may stop propagation
    try:
        done = narrate_images(_Echo(), images, ["open the drawer"] * 3, NarrativeCache(tmp_path / "narratives"),
                              progress=False)
    finally:
        logging.getLogger("spom").removeHandler(handler)
    assert done.counts["narrated"] == 3 and all(t.startswith("in the image") for t in done.texts)
    assert len(warned) == 1 and "narrative cache" in warned[0] and "no space left on device" in warned[0]


# ---- 5. a killed build ---------------------------------------------------------------------------

def _processes():
    """pid → (parent pid, state, command line) of every process (Linux /proc)."""

    out = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # ended meanwhile
            continue
        out[int(stat.parent.name)] = (int(fields[1]), fields[0], cmdline)
    return out


needs_proc = pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads processes from /proc")


@needs_proc
def test_killing_a_metaworld_build_ends_its_workers(tmp_path):
    pytest.importorskip("metaworld")
    cmd = [sys.executable, "-m", "spom.cli", "data", "metaworld", "--out", str(tmp_path / "mw"), "--episodes", "8",
           "--tasks", "drawer-open", "drawer-close", "--size", "32", "--frames", "2", "--workers", "2"]
    proc = subprocess.Popen(cmd, env={"MUJOCO_GL": "egl", **os.environ}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    workers = []
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None and len(workers) < 2:
            workers = [pid for pid, (ppid, _, cmdline) in _processes().items()
                       if ppid == proc.pid and "spawn_main" in cmdline]
            time.sleep(0.05)
        assert len(workers) == 2, "the build did not start its two workers"
        time.sleep(1.0)  # into their set-up or first episode
    finally:
        proc.kill()  # SIGKILL: the build runs no cleanup at all
        proc.wait(timeout=30)
    deadline = time.time() + 10
    alive = workers
    while alive and time.time() < deadline:
        time.sleep(0.1)
        procs = _processes()
        alive = [pid for pid in workers if pid in procs and procs[pid][1] != "Z"]  # a zombie has ended
    for pid in alive:  # not left running after the test either
        os.kill(pid, signal.SIGKILL)
    assert alive == [], "workers outlived the killed build"


@needs_proc
def test_off_linux_a_thread_ends_the_worker_with_its_parent(tmp_path):
    """The portable fallback of the above: a worker whose parent is killed notices within seconds."""

    worker = ("import os, sys, time\n"
              "sys.platform = 'darwin'  # no prctl: the watching thread\n"
              "from spom.data.workers import end_with\n"
              "end_with(os.getppid())\n"
              "time.sleep(60)\n")
    parent = ("import subprocess, sys, time\n"
              f"child = subprocess.Popen([sys.executable, '-c', {worker!r}])\n"
              "print(child.pid, flush=True)\n"
              "time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True)
    child = int(proc.stdout.readline())
    time.sleep(1.0)  # the child is watching
    proc.kill()
    proc.wait(timeout=30)
    deadline = time.time() + 10
    while time.time() < deadline and _alive(child):
        time.sleep(0.1)
    if _alive(child):
        os.kill(child, 9)
        pytest.fail("the worker outlived its killed parent")


def _alive(pid: int) -> bool:
    procs = _processes()
    return pid in procs and procs[pid][1] != "Z"


# ---- 6. a checkpoint is data, never code ---------------------------------------------------------

@pytest.fixture(scope="module")
def torchscript(tmp_path_factory):
    """A CLIP ResNet saved as OpenAI ships it: a TorchScript archive (code and weights)."""

    return save_clip_resnet(tmp_path_factory.mktemp("rn") / "ts", fmt="torchscript")


def _jit_loads(monkeypatch):
    loads, real = [], torch.jit.load

    def load(path, *args, **kw):
        loads.append(str(path))
        return real(path, *args, **kw)

    monkeypatch.setattr(torch.jit, "load", load)
    return loads


@pytest.mark.parametrize("disguise", ["RN101.pt", "open_clip_pytorch_model.bin"])
def test_a_checkpoint_naming_torchscript_is_refused_unless_trusted(trained_run, torchscript, tmp_path, monkeypatch,
                                                                   disguise):
    named = tmp_path / "weights" / disguise  # as .bin too: what the file holds counts, not its name
    named.parent.mkdir()
    shutil.copyfile(torchscript, named)
    bad = _bad_checkpoint(trained_run, tmp_path,
                          _set(("preset", "representation", "ar"), [f"clip-rn:{named}:pooled"]))
    loads = _jit_loads(monkeypatch)
    monkeypatch.delenv("SPOM_TRUST_TORCHSCRIPT", raising=False)
    with pytest.raises(SpomError) as e:
        spom.load(bad, device="cpu")
    msg = str(e.value)
    assert loads == [] and str(named) in msg and "TorchScript" in msg and "SPOM_TRUST_TORCHSCRIPT=1" in msg
    assert "\n" not in msg
    for trust in ("1", str(named)):  # every file, or this one
        monkeypatch.setenv("SPOM_TRUST_TORCHSCRIPT", trust)
        assert f"clip-rn:{named}" in spom.load(bad, device="cpu").pool.ids()
    assert loads == [str(named)] * 2


def test_torchscript_the_user_names_loads(torchscript, monkeypatch):
    loads = _jit_loads(monkeypatch)
    monkeypatch.delenv("SPOM_TRUST_TORCHSCRIPT", raising=False)
    assert create_backbone(f"clip-rn:{torchscript}").outputs["pooled"] == (1, 16)
    assert loads == [str(torchscript)]


def test_openais_own_archives_load_from_a_checkpoint(trained_run, torchscript, tmp_path, monkeypatch):
    """OpenAI's published RN101.pt (known by its SHA-256, as the clip package checks it) is trusted."""


    bad = _bad_checkpoint(trained_run, tmp_path, _set(("preset", "representation", "ar"),
                                                      [f"clip-rn:{torchscript}:pooled"]))
    monkeypatch.delenv("SPOM_TRUST_TORCHSCRIPT", raising=False)
    monkeypatch.setitem(clip_resnet.OPENAI_SHA256, hashlib.sha256(torchscript.read_bytes()).hexdigest(), "tiny")
    spom.load(bad, device="cpu")


def test_atomic_writes_get_the_mode_a_plain_open_gives(tmp_path):
    """Reports are for people to open: not the 0600 of a temp file, but 0666 less the umask."""
    import os
    import stat

    from spom.atomic import atomic_write_json

    atomic_write_json(tmp_path / "r.json", {"a": 1})
    with open(tmp_path / "plain", "w"):
        pass
    assert stat.S_IMODE(os.stat(tmp_path / "r.json").st_mode) == stat.S_IMODE(os.stat(tmp_path / "plain").st_mode)


def test_a_write_removes_the_temp_files_of_dead_writers_of_that_file_only(tmp_path):
    """A killed writer leaves `.NAME.<pid>.<random>.tmp`; the next write of NAME removes it, but not
    a live writer's (this process), nor another file's, nor a name that only looks alike."""
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    names = {"dead": f".r.json.{dead}.ab_1.tmp", "live": f".r.json.{os.getpid()}.cd2.tmp",
             "other file": f".q.json.{dead}.ab1.tmp", "not a pid": ".r.json.x1.ab1.tmp"}
    for name in names.values():
        (tmp_path / name).write_text("half")
    atomic_write_bytes(tmp_path / "r.json", b"{}")
    left = {p.name for p in tmp_path.iterdir()}
    assert names["dead"] not in left
    assert {names["live"], names["other file"], names["not a pid"], "r.json"} <= left
