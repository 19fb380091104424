"""Memory and time of training and evaluation on paper-shaped features, from the feature store vs
from the in-memory table, at 1,000 / 4,000 / 13,915 episodes (SP-RT-1's size).

Features are fabricated (no backbone runs) in the paper's λ-representation shapes: per image ViT
CLS 768, DINOv2 CLS 1024, the CLIP RN101 grid 196×1024, CLIP pooled 512, two NR embeddings (3072,
768); per instruction three language vectors. They are written through the store's own writer
(the "build"), as `spom train --features-in disk` writes them from the cache.

Each measurement runs in a fresh process, so its peak RSS (ru_maxrss) is its own:

    build   store the train split (n episodes, before + after) and a 256-episode validation split
    train   one full training epoch (fit, epochs=1: the epoch, the validation pass, calibration)
    eval    predict_logits over all n episodes

`train` and `eval` run from the store, and from the in-memory table where it fits in a third of
the memory available (the in-memory table is built from the store, as float32 tensors: what
`--features-in memory` holds). The epoch uses a small decoder (d 64, one encoder and one
decoder layer) so a full epoch of 13,915 episodes finishes here: reading the batches is then
the largest share of an epoch the store can ever add to, so its time ratio to the in-memory
table is an upper bound for the paper's decoder (25 s a step at batch 32 on this CPU:
bench_training.py).

    python benchmarks/bench_scale.py [--quick] [--sizes 1000 4000 13915] [--repeats R]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import PAPER_IMAGE, PAPER_TEXT, median, report

N_VALID, N_INSTRUCTIONS, CHUNK = 256, 54, 128


def fabricated_chunks(n: int, side: int):
    """Chunks of rows in the paper's shapes, float32 tensors of float16 values as assemble.py gives
    them from the cache. One random chunk per side, repeated: the build's time is the store's
    writing, not the fabrication."""
    import numpy as np
    import torch

    rng = np.random.default_rng(side)
    chunk = {key: torch.from_numpy(rng.standard_normal((CHUNK, *shape), dtype=np.float32).astype(np.float16)).float()
             for key, shape in PAPER_IMAGE.items()}
    for start in range(0, n, CHUNK):
        yield {key: t[:min(CHUNK, n - start)] for key, t in chunk.items()}


def table(store_root: Path, name: str, n: int, in_memory: bool):
    """The FeatureTable of split `name` (its two stored sides), or its in-memory copy."""
    import torch

    from spom.features.store import FeatureStore
    from spom.representation.assemble import FeatureTable
    from spom.representation.layout import TokenLayout

    store = FeatureStore(store_root)
    sides = [store.open(f"{name}-{side}") for side in (0, 1)]
    if in_memory:
        sides = [{k: a[torch.arange(n)].float() for k, a in s.items()} for s in sides]
    g = torch.Generator().manual_seed(0)
    texts = {k: torch.randn(N_INSTRUCTIONS, *shape, generator=g) for k, shape in PAPER_TEXT.items()}
    mask = torch.ones(N_INSTRUCTIONS, len(PAPER_TEXT), dtype=torch.bool)
    instr = torch.randint(0, N_INSTRUCTIONS, (n,), generator=g)
    labels = torch.randint(0, 2, (n,), generator=g)
    return FeatureTable(sides[0], sides[1], texts, mask, [f"task {i}" for i in range(N_INSTRUCTIONS)], instr,
                        labels, TokenLayout.from_shapes(PAPER_IMAGE, PAPER_TEXT))


def child(args) -> dict:
    """One measurement in this process; prints its figures as JSON."""
    import dataclasses

    import torch

    from spom.features.store import FeatureStore
    from spom.presets import get_preset
    from spom.train import fit, make_model, predict_logits

    torch.set_num_threads(max(1, len(os.sched_getaffinity(0))))
    root, n = Path(args.store), args.n
    started = time.perf_counter()
    if args.child == "build":
        store = FeatureStore(root)
        for name, size in (("train", n), ("valid", N_VALID)):
            for side in (0, 1):
                store.write(f"{name}-{side}", size, fabricated_chunks(size, side + (2 if name == "valid" else 0)))
        out = {"seconds": time.perf_counter() - started,
               "bytes": sum(p.stat().st_size for p in root.rglob("*.npy"))}
    else:
        in_memory = args.where == "memory"
        train = table(root, "train", n, in_memory)
        preset = get_preset("paper")
        decoder = dataclasses.replace(preset.decoder, d_model=64, n_heads=2, enc_layers=1, dec_layers=1, ff=128,
                                      head_hidden=32)
        loaded = time.perf_counter()
        if args.child == "train":
            valid = table(root, "valid", N_VALID, in_memory)
            cfg = dataclasses.replace(get_preset("offline").train, epochs=1, batch_size=32, swap_augment=0.25)
            fit(decoder, cfg, train, valid, [None] * n, progress=False)
        else:
            predict_logits(make_model(decoder, train), train)
        out = {"seconds": time.perf_counter() - loaded, "load_seconds": loaded - started}
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB
    return out


def measure(kind: str, store: Path, n: int, where: str = "disk") -> dict:
    cmd = [sys.executable, __file__, "--child", kind, "--store", str(store), "--n", str(n), "--where", where]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes, only to check the script runs")
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 4000, 13915], help="episode counts")
    p.add_argument("--repeats", type=int, default=1, help="runs of each measurement, interleaved (default 1)")
    p.add_argument("--child", choices=["build", "train", "eval"], help=argparse.SUPPRESS)
    p.add_argument("--store", help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, help=argparse.SUPPRESS)
    p.add_argument("--where", default="disk", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(args)))
        return
    from spom.features.store import available_memory

    started = time.perf_counter()
    sizes = [300, 600] if args.quick else args.sizes
    per_episode = 2 * sum(t * d for t, d in PAPER_IMAGE.values()) * 4  # float32, before + after
    results, rows = {}, []
    for n in sizes:
        with tempfile.TemporaryDirectory(prefix="spom-bench-scale-", dir=os.environ.get("SPOM_BENCH_TMP")) as tmp:
            store = Path(tmp) / "tables"
            r = {"build": measure("build", store, n)}
            fits = n * per_episode < (available_memory() or 0) / 3
            wheres = ("disk", "memory") if fits else ("disk",)
            for kind in ("train", "eval"):  # store and memory interleaved, repeated: medians
                runs = {w: [] for w in wheres}
                for _ in range(args.repeats):
                    for w in wheres:
                        runs[w].append(measure(kind, store, n, w))
                for w, rs in runs.items():
                    r[f"{kind}_{w}"] = {"seconds": median([x["seconds"] for x in rs]),
                                        "peak_rss_mb": max(x["peak_rss_mb"] for x in rs), "runs": rs}
                if fits:
                    r[f"{kind}_ratio"] = median([d["seconds"] / m["seconds"] for d, m in zip(runs["disk"], runs["memory"])])
            results[n] = r
        rows += [(f"{n}: store size (GB)", r["build"]["bytes"] / 1e9),
                 (f"{n}: store build (s)", r["build"]["seconds"]),
                 (f"{n}: in-memory table would take (GB)", n * per_episode / 1e9),
                 (f"{n}: train epoch, store: peak RSS (MB)", r["train_disk"]["peak_rss_mb"]),
                 (f"{n}: eval, store: peak RSS (MB)", r["eval_disk"]["peak_rss_mb"]),
                 (f"{n}: train epoch, store (s)", r["train_disk"]["seconds"])]
        if "train_memory" in r:
            rows += [(f"{n}: train epoch, memory: peak RSS (MB)", r["train_memory"]["peak_rss_mb"]),
                     (f"{n}: eval, memory: peak RSS (MB)", r["eval_memory"]["peak_rss_mb"]),
                     (f"{n}: train epoch, memory (s)", r["train_memory"]["seconds"]),
                     (f"{n}: epoch store / memory (median ratio)", r["train_ratio"])]
        else:
            rows.append((f"{n}: in-memory table", "does not fit"))
    lo, hi = sizes[0], sizes[-1]
    growth = max(results[hi][k]["peak_rss_mb"] for k in ("train_disk", "eval_disk")) - \
        max(results[lo][k]["peak_rss_mb"] for k in ("train_disk", "eval_disk"))
    report("scale", rows, {"sizes": sizes, "results": {str(k): v for k, v in results.items()},
                           "per_episode_in_memory_bytes": per_episode, "decoder": "d 64, 1+1 layers, ff 128"},
           started, args.quick)
    print(f"peak RSS growth from {lo:,} to {hi:,} episodes: {growth:.0f} MB")


if __name__ == "__main__":
    main()
