"""How many CPU threads torch gets: the cores actually free to this process, not the machine's.

torch's default is one intra-op thread per core of the machine. On a robot's computer or a
shared machine other processes hold some of those cores, and then OpenMP threads wait on one
another: measured on 2 cores, one training epoch took 6.5-6.9 s quiet and, next to one other
process doing small matmuls, 86 s with torch's default threads and 10 s with one thread.

`free_cores()` counts the cores this process may use (CPU affinity, cgroup quota) less those
other processes are busy on right now; `set_threads(None)` gives torch that many.
No third-party import at module level: importable without torch.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

from spom.errors import SpomError

# Module-level so that a test can point them at files of its own.
CGROUP_V2_CPU_MAX = Path("/sys/fs/cgroup/cpu.max")  # "max 100000" or "<quota> <period>"
CGROUP_V1_QUOTA = Path("/sys/fs/cgroup/cpu/cpu.cfs_quota_us")  # -1: no quota
CGROUP_V1_PERIOD = Path("/sys/fs/cgroup/cpu/cpu.cfs_period_us")
PROC_STAT = Path("/proc/stat")
PROC_SELF_STAT = Path("/proc/self/stat")
LOAD_WINDOW_S = 0.1  # how long free_cores() watches the CPUs


def affinity_cores() -> int:
    """CPUs this process may run on (taskset, a container's cpuset)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # macOS, Windows
        return max(1, os.cpu_count() or 1)


def _read(path: Path) -> str | None:
    try:
        return path.read_text().strip()
    except OSError:
        return None


def quota_cores() -> int | None:
    """The cgroup CPU quota (a container's --cpus, a systemd CPUQuota) in whole cores, rounded
    up; None without one. cgroup v2 first, then v1."""
    text = _read(CGROUP_V2_CPU_MAX)
    if text:
        quota, _, period = text.partition(" ")
        try:
            if quota != "max":
                return max(1, math.ceil(int(quota) / int(period or 100000)))
        except (ValueError, ZeroDivisionError):
            pass
        return None
    quota, period = _read(CGROUP_V1_QUOTA), _read(CGROUP_V1_PERIOD)
    try:
        if quota is not None and period is not None and int(quota) > 0:
            return max(1, math.ceil(int(quota) / int(period)))
    except (ValueError, ZeroDivisionError):
        pass
    return None


def _cpu_times(cpus: set[int] | None) -> tuple[float, float] | None:
    """(busy, total) clock ticks summed over `cpus` (every CPU if None), from /proc/stat."""
    text = _read(PROC_STAT)
    if text is None:
        return None
    busy = total = 0.0
    for line in text.splitlines():
        name, *fields = line.split()
        if not name.startswith("cpu") or name == "cpu":
            continue
        try:
            cpu = int(name[3:])
            # user nice system idle iowait irq softirq steal (guest is inside user already)
            ticks = [float(v) for v in fields[:8]]
        except ValueError:
            continue
        if cpus is not None and cpu not in cpus:
            continue
        idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0.0)
        total += sum(ticks)
        busy += sum(ticks) - idle
    return (busy, total) if total else None


def _own_ticks() -> float | None:
    """This process's CPU time (all its threads) in clock ticks, from /proc/self/stat."""
    text = _read(PROC_SELF_STAT)
    if text is None:
        return None
    try:  # the command name (field 2) may hold spaces: count fields after its ')'
        fields = text.rpartition(")")[2].split()
        return float(fields[11]) + float(fields[12])  # utime, stime
    except (IndexError, ValueError):
        return None


def busy_cores(window: float = LOAD_WINDOW_S) -> float | None:
    """How many of this process's CPUs other processes kept busy over the last `window`
    seconds; None where it cannot be measured.

    Why this measure: the 1-minute load average reacts in tens of seconds (a load started just
    before spom would not show), counts this process's own threads once they run, and in a
    container counts the whole host, whose other cores spom cannot use anyway. /proc/stat's
    per-CPU times, read twice `window` apart and summed over the CPUs in our affinity set only,
    say how busy exactly those cores are now; this process's own CPU time over the same window
    (/proc/self/stat) is subtracted. A 0.1 s window is cheap next to importing torch, and long
    enough for a process that computes to show (a busy core is busy for all of it)."""
    try:
        cpus = set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = None
    first, own0 = _cpu_times(cpus), _own_ticks()
    if first is None:
        return None
    time.sleep(window)
    second, own1 = _cpu_times(cpus), _own_ticks()
    if second is None or second[1] <= first[1]:
        return None
    n = len(cpus) if cpus is not None else (os.cpu_count() or 1)
    busy = second[0] - first[0]
    if own0 is not None and own1 is not None:
        busy -= own1 - own0
    # total ticks over the window are n CPUs × the window: busy / total × n = cores busy
    return max(0.0, busy / (second[1] - first[1]) * n)


def _load_average_busy() -> float | None:
    """Fallback where /proc/stat is missing (macOS): the 1-minute load average, which counts
    runnable processes; this process has just started, so its own share is small."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


def free_cores(window: float = LOAD_WINDOW_S) -> int:
    """Cores free to this process now: its CPU affinity, capped by the cgroup quota, less the
    cores other processes keep busy (a core counts as taken when more than half busy);
    at least 1."""
    cores = affinity_cores()
    quota = quota_cores()
    if quota is not None:
        cores = min(cores, quota)
    busy = busy_cores(window)
    if busy is None:
        busy = _load_average_busy()
    if busy is not None:
        # With a quota, others' load on the host's cores need not be ours: take what is idle
        # of our CPUs, but never more than the quota.
        idle = affinity_cores() - busy
        cores = min(cores, math.floor(idle + 0.5))
    return max(1, cores)


def set_threads(n: int | None = None) -> int:
    """torch's intra-op threads (and inter-op threads, while they can still be set): exactly
    `n`, else $SPOM_THREADS when set, else `free_cores()`. Returns the number used."""
    if n is None and os.environ.get("SPOM_THREADS"):
        text = os.environ["SPOM_THREADS"]
        if not text.strip().isdigit():
            raise SpomError(f"SPOM_THREADS: must be a whole number of at least 1 (got {text!r})")
        n = int(text)
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise SpomError(f"--threads: must be at least 1 (got {n!r})")
    if n is None:
        n = free_cores()  # measured before torch's import, which keeps this process busy
    import torch

    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(n)
    except RuntimeError:  # only settable once, before any inter-op work has started
        pass
    return n


def spare_core(device, threads: int | None = None) -> bool:
    """Whether a thread beside torch's compute (reading the next batch) has a core of its own:
    torch computes on a GPU, or on fewer threads than this process's cores. `threads`: the
    torch threads computing on those cores (default this process's own; several workers': their
    sum). Where torch's threads hold every core, such a thread only slows them: on 2 cores,
    EfficientNet features came at 97 images/s with one, 129 without (benchmarks/bench_features.py,
    one run)."""
    import torch

    if threads is None:
        threads = torch.get_num_threads()
    return torch.device(device).type != "cpu" or threads < affinity_cores()
