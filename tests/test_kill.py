"""`spom train` killed with SIGKILL at chosen points, then the same command run again to its end:
the result is the uninterrupted run's, the cache holds no corrupt entry and no temp file is left.
Two evaluations on one cache at once both finish, agree, and leave only valid entries.

A kill point is the N-th feature-cache write (killed before its rename: the entry's temp file is
on disk) or the N-th epoch record; N is drawn with a fixed seed, and the process kills itself
with SIGKILL there (no handler, no cleanup), so each point is the same on every machine.
"""

from __future__ import annotations

import os
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import spom
from conftest import preset_file, tiny_preset, write_synthetic
from spom.data.layout import read_dataset
from spom.experiment import load_tables, resolve_representation
from spom.features.cache import FeatureCache
from spom.presets import get_preset

SEEDS, EPOCHS = ("0", "1"), 3

# Runs `spom` as `python -m spom.cli` does, killing itself at the point named in argv[1:3].
KILLER = """
import os, signal, sys
import spom.runlog
from spom.cli import main

kind, n, cache = sys.argv[1], int(sys.argv[2]), os.path.abspath(sys.argv[3])
calls = [0]

def counted():
    calls[0] += 1
    if calls[0] == n:
        os.kill(os.getpid(), signal.SIGKILL)

if kind == "cache-write":  # the N-th entry's temp file written, not yet renamed into place
    real_replace = os.replace
    def replace(src, dst, **kw):
        if os.path.abspath(dst).startswith(cache + os.sep):
            counted()
        return real_replace(src, dst, **kw)
    os.replace = replace
else:  # "epoch": the N-th epoch over all seeds ended, before its record is written
    real_writer = spom.runlog.EpochLog.writer
    def writer(self, model, seed):
        write = real_writer(self, model, seed)
        def killing(record):
            counted()
            write(record)
        return killing
    spom.runlog.EpochLog.writer = writer
sys.exit(main(sys.argv[4:]))
"""


def _env():
    return {**os.environ, "SPOM_THREADS": "1"}


def _train_args(setup, out, cache):
    return ["train", "--data", str(setup["data"]), "--out", str(out), "--cache", str(cache),
            "--preset", setup["preset"], "--device", "cpu", "--seeds", *SEEDS]


def _spom(argv, timeout=600):
    return subprocess.run([sys.executable, "-m", "spom.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, env=_env())


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A small dataset and the uninterrupted run on a fresh cache: what every rerun must end as."""
    root = tmp_path_factory.mktemp("kill")
    setup = {"data": write_synthetic(root / "data", counts=(("train", 16), ("valid", 8), ("test", 8))),
             "preset": preset_file(root, tiny_preset(EPOCHS)), "root": root}
    got = _spom(_train_args(setup, root / "reference", root / "reference-cache"))
    assert got.returncode == 0, got.stderr[-2000:]
    setup["features"] = _entries(root / "reference-cache")
    setup["entries"] = len(setup["features"])
    return setup


def _points():
    """Two cache writes (the entries of a run, counted in the reference run, are about 60) and
    one epoch of the 2 x 3; fixed by the seed."""
    rng = random.Random(9)
    return [("cache-write", n) for n in sorted(rng.sample(range(2, 60), 2))] + \
        [("epoch", rng.randint(2, len(SEEDS) * EPOCHS))]


POINTS = _points()


@pytest.fixture(scope="module", params=POINTS, ids=[f"{k}-{n}" for k, n in POINTS])
def rerun(request, setup):
    """The run killed at a point, then the same command again: (out, cache, the entries the
    killed run left {path in the cache: arrays})."""
    kind, n = request.param
    folder = setup["root"] / f"{kind}-{n}"
    out, cache = folder / "run", folder / "cache"
    assert n < setup["entries"] or kind == "epoch"
    killed = subprocess.run([sys.executable, "-c", KILLER, kind, str(n), str(cache), *_train_args(setup, out, cache)],
                            capture_output=True, text=True, timeout=600, env=_env())
    assert killed.returncode == -9, killed.stderr[-2000:]
    if kind == "cache-write":
        assert list(cache.rglob(".*.tmp")), "the kill left no temp file to clean up"
    left = _entries(cache)
    again = _spom(_train_args(setup, out, cache))
    assert again.returncode == 0, again.stderr[-2000:]
    return out, cache, left


def _entries(cache: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for path in cache.rglob("*.npz"):
        with np.load(path) as z:
            out[str(path.relative_to(cache))] = {k: z[k] for k in z.files}
    return out


def _same_arrays(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def _files(run: Path) -> dict[str, bytes]:
    """What a run wrote that is the same in every uninterrupted run: the checkpoints whole, the
    reports with the run's own folder named RUN."""
    files = {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*"))
             if p.is_file() and "checkpoint" in p.parts}
    for name in ("train_report.json", "test_report.json"):
        files[name] = (run / name).read_text().replace(str(run), "RUN").encode()
    return files


def _leftovers(*roots: Path) -> list[str]:
    # temp files and folders: .NAME.<pid>.*.tmp, .checkpoint.tmp, .checkpoint.old, .spom-pending
    return sorted(str(p) for root in roots for p in root.rglob(".*"))


def test_a_rerun_after_a_kill_leaves_no_temp_file_and_a_whole_cache(setup, rerun):
    out, cache, _ = rerun
    assert _leftovers(out, cache) == []
    # the same features again: every one read from the cache, none corrupt
    ds = read_dataset(setup["data"])
    _, _, again = load_tables(ds, resolve_representation(get_preset(setup["preset"]), ds), cache, progress=False)
    assert again.stats["misses"] == 0 and again.stats["corrupt"] == 0 and again.stats["hits"] > 0
    assert sum(1 for _ in cache.rglob("*.npz")) == setup["entries"]


def test_the_entries_a_killed_run_left_are_the_uninterrupted_runs(setup, rerun):
    _, _, left = rerun
    reference = setup["features"]
    assert left, "the kill came before any entry was written"
    for path, arrays in left.items():
        assert _same_arrays(arrays, reference[path]), path


def test_a_rerun_after_a_kill_ends_as_the_uninterrupted_run(setup, rerun):
    out, cache, _ = rerun
    reference = setup["features"]
    assert [p for p, arrays in _entries(cache).items() if not _same_arrays(arrays, reference[p])] == []
    files, want = _files(out), _files(setup["root"] / "reference")
    assert sorted(files) == sorted(want)
    for name, data in files.items():
        assert data == want[name], f"{name} differs from the uninterrupted run's"


def test_two_evals_at_once_on_one_cache_agree_and_leave_it_whole(setup, tmp_path):
    data = write_synthetic(tmp_path / "data", counts=(("train", 2), ("valid", 2), ("test", 32)), seed=3)
    checkpoint, cache = setup["root"] / "reference" / "checkpoint", tmp_path / "cache"
    procs = [subprocess.Popen([sys.executable, "-m", "spom.cli", "eval", "--checkpoint", str(checkpoint),
                               "--data", str(data), "--cache", str(cache), "--device", "cpu",
                               "--report", str(tmp_path / f"eval{i}" / "report.json")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
             for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]
    # byte for byte, whichever of them computed an entry first: features are computed in fixed
    # batches, whatever the cache held when a process looked
    assert (tmp_path / "eval0" / "report.json").read_bytes() == (tmp_path / "eval1" / "report.json").read_bytes()
    assert _leftovers(cache) == []
    model = spom.load(checkpoint)
    whole = FeatureCache(cache)
    model.predict_episodes(read_dataset(data).split("test"), cache=whole, progress=False)
    assert whole.stats["misses"] == 0 and whole.stats["corrupt"] == 0 and whole.stats["hits"] > 0
