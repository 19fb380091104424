"""spom.threads: torch's threads fit the cores free to this process (affinity, cgroup quota,
other processes' load); --threads N sets them exactly."""

import os

import pytest
import torch

from spom import threads
from spom.errors import SpomError


@pytest.fixture
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.fixture
def no_cgroup(monkeypatch, tmp_path):
    """Every cgroup file points at a missing path: no quota."""
    for name in ("CGROUP_V2_CPU_MAX", "CGROUP_V1_QUOTA", "CGROUP_V1_PERIOD"):
        monkeypatch.setattr(threads, name, tmp_path / "missing" / name)
    return tmp_path


def test_set_threads_exactly(restore_threads):
    assert threads.set_threads(3) == 3
    assert torch.get_num_threads() == 3
    assert threads.set_threads(1) == 1
    assert torch.get_num_threads() == 1


@pytest.mark.parametrize("bad", [0, -2, True, 1.5])
def test_set_threads_rejects(bad, restore_threads):
    with pytest.raises(SpomError, match="--threads: must be at least 1"):
        threads.set_threads(bad)


def test_auto_is_within_affinity(restore_threads):
    n = threads.free_cores()
    assert 1 <= n <= len(os.sched_getaffinity(0))
    used = threads.set_threads(None)
    assert 1 <= used <= len(os.sched_getaffinity(0)) and torch.get_num_threads() == used


def test_cgroup_v2_quota(no_cgroup, monkeypatch):
    cpu_max = no_cgroup / "cpu.max"
    monkeypatch.setattr(threads, "CGROUP_V2_CPU_MAX", cpu_max)
    monkeypatch.setattr(threads, "affinity_cores", lambda: 8)
    monkeypatch.setattr(threads, "busy_cores", lambda window=0: 0.0)  # a quiet machine
    assert threads.free_cores() == 8
    cpu_max.write_text("max 100000\n")
    assert threads.quota_cores() is None and threads.free_cores() == 8
    cpu_max.write_text("150000 100000\n")  # docker --cpus 1.5
    assert threads.quota_cores() == 2 and threads.free_cores() == 2
    cpu_max.write_text("50000 100000\n")
    assert threads.free_cores() == 1
    cpu_max.write_text("garbage\n")
    assert threads.quota_cores() is None


def test_cgroup_v1_quota(no_cgroup, monkeypatch):
    quota, period = no_cgroup / "cpu.cfs_quota_us", no_cgroup / "cpu.cfs_period_us"
    monkeypatch.setattr(threads, "CGROUP_V1_QUOTA", quota)
    monkeypatch.setattr(threads, "CGROUP_V1_PERIOD", period)
    monkeypatch.setattr(threads, "affinity_cores", lambda: 8)
    monkeypatch.setattr(threads, "busy_cores", lambda window=0: 0.0)
    quota.write_text("-1\n")
    period.write_text("100000\n")
    assert threads.quota_cores() is None and threads.free_cores() == 8
    quota.write_text("300000\n")
    assert threads.free_cores() == 3


def test_the_real_quota_lowers_the_result(no_cgroup, monkeypatch):
    """With the real affinity and load: a quota of one core gives one thread."""
    cpu_max = no_cgroup / "cpu.max"
    cpu_max.write_text("100000 100000\n")
    monkeypatch.setattr(threads, "CGROUP_V2_CPU_MAX", cpu_max)
    assert threads.free_cores() == 1


@pytest.mark.parametrize("busy, free", [(0.0, 4), (0.4, 4), (1.0, 3), (2.6, 1), (3.9, 1), (9.0, 1)])
def test_other_processes_load(busy, free, no_cgroup, monkeypatch):
    monkeypatch.setattr(threads, "affinity_cores", lambda: 4)
    monkeypatch.setattr(threads, "busy_cores", lambda window=0: busy)
    assert threads.free_cores() == free


def test_busy_cores_from_proc_stat(no_cgroup, monkeypatch):
    """Two /proc/stat readings: cpu0 fully busy, cpu1 idle over the window; this process idle."""
    stats = iter(["cpu  0 0 0 0\ncpu0 100 0 0 0 0 0 0 0\ncpu1 0 0 0 100 0 0 0 0\n",
                  "cpu  0 0 0 0\ncpu0 200 0 0 0 0 0 0 0\ncpu1 0 0 0 200 0 0 0 0\n"])
    monkeypatch.setattr(threads, "_read", lambda path: next(stats) if path == threads.PROC_STAT else None)
    monkeypatch.setattr(threads.os, "sched_getaffinity", lambda pid: {0, 1})
    assert threads.busy_cores(0) == pytest.approx(1.0)


def test_busy_cores_measures_a_process_that_computes():
    """A child spinning on one core shows as about one busy core (where /proc/stat exists)."""
    import subprocess
    import sys
    import time

    if not threads.PROC_STAT.exists():
        pytest.skip("no /proc/stat")
    child = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        busy = threads.busy_cores(0.3)
    finally:
        child.kill()
        child.wait()
    assert busy is not None and busy >= 0.6  # others (the suite's neighbours) may add more


def test_cli_threads(restore_threads, capsys, monkeypatch):
    """--threads through main(): N < 1 is one line, exit 2; N is applied before the command runs."""
    import argparse

    from spom.cli import main
    from spom.cli.common import runtime_args

    seen = {}

    def probe(sub):
        q = sub.add_parser("probe")
        runtime_args(q)
        q.set_defaults(func=lambda a: seen.setdefault("threads", torch.get_num_threads()))

    import spom.cli as cli

    original = cli.build_parser

    def build_parser():
        p = original()
        probe(next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)))
        return p

    monkeypatch.setattr(cli, "build_parser", build_parser)
    assert main(["probe", "--threads", "0"]) == 2
    assert capsys.readouterr().err == "spom: error: --threads: must be at least 1 (got 0)\n"
    assert main(["probe", "--threads", "2"]) == 0 and seen["threads"] == 2
    seen.clear()
    assert main(["probe"]) == 0 and 1 <= seen["threads"] <= len(os.sched_getaffinity(0))


def test_spom_threads_sets_the_default_and_a_bad_value_is_one_line(monkeypatch):
    import torch

    from spom.errors import SpomError
    from spom.threads import set_threads

    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("SPOM_THREADS", "2")
        assert set_threads(None) == 2 == torch.get_num_threads()
        assert set_threads(1) == 1  # --threads wins over the variable
        monkeypatch.setenv("SPOM_THREADS", "many")
        with pytest.raises(SpomError, match="SPOM_THREADS: must be a whole number"):
            set_threads(None)
    finally:
        torch.set_num_threads(before)


def test_a_loading_thread_beside_torch_gets_a_core_only_where_one_is_free(restore_threads, monkeypatch):
    """spare_core: torch on fewer threads than the cores, or on a GPU, leaves a core for a thread
    that reads the next batch; torch on every core does not."""
    monkeypatch.setattr(threads, "affinity_cores", lambda: 2)
    torch.set_num_threads(2)
    assert not threads.spare_core("cpu")
    assert threads.spare_core("cuda")  # the GPU computes; the CPUs are free (no GPU needed to ask)
    torch.set_num_threads(1)
    assert threads.spare_core(torch.device("cpu"))
    assert not threads.spare_core("cpu", threads=2)  # two workers of one thread each hold both cores
