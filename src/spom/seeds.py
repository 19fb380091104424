"""The seeds of a run trained one after another, or side by side (`spom train --parallel-seeds`):
one worker process per CUDA device, or on CPUs one per thread the run has (--threads; each
worker then runs torch on its share). A seed's model is the same wherever it trains (fit is seeded);
results come back in seed order, each with the epoch records the run's log writes.

The feature tables go to the workers without copies: in-memory tensors through shared memory
(torch.multiprocessing), stored ones by path (features/store.py).
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ProcessPoolExecutor

import torch

from spom.errors import SpomError
from spom.threads import set_threads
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


def trained(decoder, cfg, train, valid, tasks, seeds, *, parallel: bool, device, desc, pool=None,
            precision="fp32", progress=True, on_epoch=None, group=None):
    """(seed, model, history) for each seed, in order. on_epoch(seed) gives the epoch callback of
    that seed's model: called as each epoch ends when training here, after the model comes back
    from a worker otherwise. group: this process's share of torchrun's (spom.distributed)."""
    if parallel:
        check_parallel(cfg, group)
    if not parallel or len(seeds) < 2:
        for seed in seeds:
            model, hist = fit(decoder, dataclasses.replace(cfg, seed=seed), train, valid, tasks, progress,
                              desc=f"{desc} seed {seed}", pool=pool, device=device, precision=precision,
                              on_epoch=on_epoch(seed) if on_epoch else None, group=group)
            yield seed, model, hist
        return
    import torch.multiprocessing as mp

    from spom.train import make_model

    devices = workers_for(device, len(seeds))
    threads = max(1, torch.get_num_threads() // len(devices)) if device.type == "cpu" else torch.get_num_threads()
    with ProcessPoolExecutor(len(devices), mp_context=mp.get_context("spawn")) as workers:
        jobs = [workers.submit(_fit_in_worker, threads, str(devices[i % len(devices)]),
                               (decoder, dataclasses.replace(cfg, seed=seed), train, valid, tasks, False),
                               {"desc": f"{desc} seed {seed}", "precision": precision})
                for i, seed in enumerate(seeds)]
        for seed, job in zip(seeds, jobs):
            state, hist, records = job.result()
            model = make_model(decoder, train)
            model.load_state_dict(state)
            model.to(device).eval()
            if on_epoch:
                write = on_epoch(seed)
                for record in records:
                    write(record)
            yield seed, model, hist
