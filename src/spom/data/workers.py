"""Simulator builders' episode making, in this process or in worker processes.

A builder gives a maker factory (a picklable callable, e.g. a class and its options) whose
product has make(plan) -> list of episode dicts and close(); plans travel in units (lists) so a
worker keeps its simulators warm across a unit. Workers are spawned (no GL context or simulator
state inherited), ignore Ctrl-C (the parent stops them after their current episode) and end
with the build process even when it is killed.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Callable

from spom.errors import SpomError

_MAKER = None
_STOP = None  # set by the parent when the build is interrupted
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _worker_init(new_maker: Callable, quiet: Callable[[], None], stop, parent: int) -> None:
    global _MAKER, _STOP
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    end_with(parent)
    quiet()
    _MAKER, _STOP = new_maker(), stop


def end_with(parent: int) -> None:
    """This worker ends when the build process does, even killed (SIGKILL runs no clean-up, and
    an orphaned worker would hold its simulators forever): Linux sends it SIGTERM then; elsewhere
    a thread watches for the parent to change."""
    try:
        watched = sys.platform.startswith("linux") and ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM) == 0
    except (OSError, AttributeError):
        watched = False
    if os.getppid() != parent:  # gone already, before that took effect
        os._exit(1)
    if not watched:
        def watch():
            while os.getppid() == parent:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, name="spom-parent-watch", daemon=True).start()


def _worker_run(plans: list) -> list[dict]:
    results = []
    for p in plans:
        if _STOP.is_set():
            break
        results.extend(_MAKER.make(p))
    return results


def make_episodes(units: list[list], new_maker: Callable, quiet: Callable[[], None], workers: int,
                  save: Callable[[list[dict]], None], simulator: str) -> None:
    """make() every plan of `units` and save() each result list as it comes: here with
    workers == 1 (or a single unit), else in `workers` processes. `quiet` silences the
    simulator's warnings (run in each worker; here, within a warnings context)."""
    if workers == 1 or len(units) <= 1:
        maker = new_maker()
        try:
            with warnings.catch_warnings():
                quiet()
                for p in (p for unit in units for p in unit):
                    save(maker.make(p))
        finally:
            maker.close()
        return
    # A process pool (unlike multiprocessing.Pool) reports a worker that died instead of
    # waiting forever.
    context = multiprocessing.get_context("spawn")
    stop = context.Event()
    with ProcessPoolExecutor(min(workers, len(units)), context, _worker_init,
                             (new_maker, quiet, stop, os.getpid())) as pool:
        futures = [pool.submit(_worker_run, unit) for unit in units]
        try:
            for done in as_completed(futures):
                save(done.result())
        except BrokenProcessPool as e:
            raise SpomError(f"a {simulator} worker process died; when building from a script, "
                            "put the call under `if __name__ == '__main__':`") from e
        except BaseException:  # e.g. Ctrl-C: workers stop after their current episode
            stop.set()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
