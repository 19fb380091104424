"""The models of a run (each variant's seeds) trained one after another, or side by side (`spom
train --parallel-seeds`): one worker process per CUDA device, or on CPUs one per thread the run
has (--threads; each worker then runs torch on its share: one thread each on 2 cores). A
worker reads its next batch in line unless the workers leave a core free. A model is the same wherever it
trains at the same thread count (fit is seeded); results come back in job order, each with the
epoch records the run's log writes.

The feature tables go to the workers without copies: in-memory tensors through shared memory
(torch.multiprocessing), stored ones by path (features/store.py).
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ProcessPoolExecutor
from typing import NamedTuple

import torch

from spom.errors import SpomError
from spom.threads import set_threads, spare_core
from spom.train import fit


def workers_for(device: torch.device, seeds: int) -> list[torch.device]:
    """The device of each worker: one per CUDA device, else one per thread this process has
    (--threads: the cores free to it), at most one per seed."""
    if device.type == "cuda":
        devices = [torch.device("cuda", i) for i in range(torch.cuda.device_count())]
    elif device.type == "cpu":
        devices = [device] * torch.get_num_threads()
    else:
        raise SpomError(f"--parallel-seeds: runs on CUDA devices or CPUs, not {device}")
    return devices[:max(1, seeds)]


def check_parallel(cfg, group) -> None:
    """What --parallel-seeds cannot do, as one line."""
    if group is not None:
        raise SpomError("--parallel-seeds: not under torchrun, whose processes already share each model")
    if cfg.unfreeze:
        raise SpomError("--parallel-seeds: not with --unfreeze (each worker would need its own copy of the backbones)")


def _fit_in_worker(threads: int, device: str, args: tuple, kwargs: dict):
    set_threads(threads)
    records = []
    model, hist = fit(*args, **kwargs, device=device, on_epoch=records.append)
    return model.cpu().state_dict(), hist, records


class Job(NamedTuple):
    """One model of a run: its decoder and seed, a name for progress, its training table and
    each training sample's task (swap candidates)."""
    decoder: object
    seed: int
    desc: str
    train: object
    tasks: list


def trained(jobs: list[Job], cfg, valid, *, parallel: bool, device, pool=None,
            precision="fp32", progress=True, on_epoch=None, group=None):
    """(decoder, seed, model, history) for each job, in order.
    on_epoch(variant, seed) gives the epoch callback of that model: called as each epoch ends
    when training here, after the model comes back from a worker otherwise. In parallel, every
    job is queued at once, so a worker that finishes one variant's seeds starts the next
    variant's. group: this process's share of torchrun's (spom.distributed)."""
    if parallel:
        check_parallel(cfg, group)
    if not parallel or len(jobs) < 2:
        for decoder, seed, desc, train, tasks in jobs:
            model, hist = fit(decoder, dataclasses.replace(cfg, seed=seed), train, valid, tasks, progress,
                              desc=f"{desc} seed {seed}", pool=pool, device=device, precision=precision,
                              on_epoch=on_epoch(decoder.variant, seed) if on_epoch else None, group=group)
            yield decoder, seed, model, hist
        return
    import torch.multiprocessing as mp

    from spom.train import make_model

    devices = workers_for(device, len(jobs))
    threads = max(1, torch.get_num_threads() // len(devices)) if device.type == "cpu" else torch.get_num_threads()
    # a worker reads its next batch in a thread only where the workers leave a core free for it
    prefetch = spare_core(device, threads * len(devices))
    workers = ProcessPoolExecutor(len(devices), mp_context=mp.get_context("spawn"))
    try:
        futures = [workers.submit(_fit_in_worker, threads, str(devices[i % len(devices)]),
                                  (decoder, dataclasses.replace(cfg, seed=seed), train, valid, tasks, False),
                                  {"desc": f"{desc} seed {seed}", "precision": precision, "prefetch": prefetch})
                   for i, (decoder, seed, desc, train, tasks) in enumerate(jobs)]
        for (decoder, seed, _, train, _), future in zip(jobs, futures):
            state, hist, records = future.result()
            model = make_model(decoder, train)
            model.load_state_dict(state)
            model.to(device).eval()
            if on_epoch:
                write = on_epoch(decoder.variant, seed)
                for record in records:
                    write(record)
            yield decoder, seed, model, hist
    finally:  # on an error or an early stop, the jobs not yet started are dropped
        workers.shutdown(cancel_futures=True)
