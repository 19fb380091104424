"""Feature extraction throughput: our pipeline vs the bare backbone, EfficientNet-Lite0, batch 16.

    pipeline   encode_cached(JPEG paths, fresh FeatureCache): hash the file bytes, decode,
               normalise, forward, float16, write one cache entry per image
    bare       the network alone (bb.run: the folded copy encode uses) on the same images, already
               preprocessed; on a CPU it runs CPU_CHUNK images at a time (backbones/efficientnet.py)
    whole      the folded copy on the batch of 16 at once, no chunks (spom before chunking)
    unfolded   the network as loaded (bb.forward_batch, the fine-tuning path): what folding the
               batch norms into the convolutions and channels-last memory save
    all hits   encode_cached again on the same cache: every entry read back, no forward
    one call   encode_cached on all the images at once (cold cache), batches read in line where
               torch's threads hold every core (spom.threads.spare_core), and again with a
               thread reading the next batch meanwhile regardless (spom before that rule)

The machine is shared and its load swings within seconds, so the comparison is made batch by
batch: for each batch of 16 images, bare, pipeline and all-hits run back to back; the overhead
ratio is the median of the per-batch pipeline/bare ratios, images/s come from median batch
times. Also the per-image cost of each pipeline step on its own.

    python benchmarks/bench_features.py [--quick]
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from _common import median, parse_args, percentile, photo_like, report, timed

import spom.features.extract as extract
from spom.backbones import create_backbone
from spom.backbones.efficientnet import CPU_CHUNK, _forward, preprocess
from spom.data.images import load_rgb, save_jpeg
from spom.features.cache import FeatureCache, image_key
from spom.features.extract import _to_store, encode_cached

BATCH = 16


def main():
    args = parse_args(__doc__.splitlines()[0])
    started = time.perf_counter()
    n, rounds = (32, 1) if args.quick else (256, 2)
    with tempfile.TemporaryDirectory(prefix="spom-bench-features-") as tmp:
        run(Path(tmp), n, rounds, args.quick, started)


def run(tmp: Path, n: int, rounds: int, quick: bool, started: float):
    rng = np.random.default_rng(0)
    (tmp / "images").mkdir()
    paths = [tmp / "images" / f"{i:04d}.jpg" for i in range(n)]
    for p in paths:
        save_jpeg(photo_like(rng), p)
    load_s, bb = timed(create_backbone, "efficientnet-lite0")
    decoded = [load_rgb(p) for p in paths]
    x = preprocess(decoded, bb.size)

    def bare(b):
        with torch.inference_mode():
            bb.run(x[b:b + BATCH])

    def whole(b):
        with torch.inference_mode():
            _forward(bb._folded, x[b:b + BATCH].to(memory_format=torch.channels_last), bb.grid_block)

    def unfolded(b):
        with torch.inference_mode():
            bb.forward_batch(x[b:b + BATCH])

    def one_call(r, background):
        spare = extract.spare_core
        if background:
            extract.spare_core = lambda device: True
        try:
            return timed(encode_cached, bb, paths, FeatureCache(tmp / f"one{r}-{background}"), BATCH, False)[0]
        finally:
            extract.spare_core = spare

    bare(0), whole(0), unfolded(0), bb.encode(decoded[:BATCH])  # warm-up: first calls build kernels, allocate
    t_bare, t_whole, t_unfolded, t_pipe, t_hits, t_inline, t_background = [], [], [], [], [], [], []
    for r in range(rounds):
        cache = FeatureCache(tmp / f"cache{r}")
        for b in range(0, n, BATCH):
            chunk = paths[b:b + BATCH]
            t_bare.append(timed(bare, b)[0])
            t_whole.append(timed(whole, b)[0])
            t_unfolded.append(timed(unfolded, b)[0])
            t_pipe.append(timed(encode_cached, bb, chunk, cache, BATCH, False)[0])
            t_hits.append(timed(encode_cached, bb, chunk, cache, BATCH, False)[0])
        # the second pass reads back what the first wrote: counted as reused, not as hits
        assert cache.stats["misses"] == n and cache.stats["reused"] == n, cache.stats
        t_inline.append(one_call(r, False))
        t_background.append(one_call(r, True))
    ratios = [p / b for p, b in zip(t_pipe, t_bare)]
    speedups = [u / b for u, b in zip(t_unfolded, t_bare)]

    # Each pipeline step on its own, per image (ms), same images.
    sample = bb.encode(decoded[:1])
    arrays = {k: _to_store(v[0]) for k, v in sample.items()}
    probe = FeatureCache(tmp / "probe")
    steps = {
        "hash (sha256 of file)": lambda: [image_key(p) for p in paths],
        "decode JPEG (load_rgb)": lambda: [load_rgb(p) for p in paths],
        "preprocess (normalise, channels-last)": lambda: [preprocess(decoded[b:b + BATCH], bb.size)
                                                 for b in range(0, n, BATCH)],
        "cache write (npz, atomic)": lambda: [probe.put(bb.id, f"{i:064x}", arrays) for i in range(n)],
        "cache read (npz)": lambda: [probe.get(bb.id, f"{i:064x}") for i in range(n)],
    }
    step_ms = {k: median([timed(f)[0] for _ in range(3)]) / n * 1e3 for k, f in steps.items()}

    ips = lambda ts: BATCH / median(ts)  # noqa: E731
    rows = [("images (224×224 JPEG) × passes", f"{n} × {rounds}"),
            ("backbone load (s)", load_s),
            ("bare: folded network, run (images/s)", ips(t_bare)),
            (f"  chunks of {CPU_CHUNK} on a CPU", "yes" if bb.device.type == "cpu" else "no (not a CPU)"),
            ("whole: folded network, 16 at once (images/s)", ips(t_whole)),
            ("whole / bare time (median ratio)", median([w / b for w, b in zip(t_whole, t_bare)])),
            ("unfolded network, forward_batch (images/s)", ips(t_unfolded)),
            ("unfolded / folded time (median ratio)", median(speedups)),
            (f"one call, {n} images, {'reads in line' if not extract.spare_core(bb.device) else 'a reading thread'}"
             " as chosen (images/s)", n / median(t_inline)),
            (f"one call, {n} images, a reading thread regardless (images/s)", n / median(t_background)),
            ("  regardless / as chosen time", median(t_background) / median(t_inline)),
            ("pipeline, cold cache (images/s)", ips(t_pipe)),
            ("pipeline, all cache hits (images/s)", ips(t_hits)),
            ("pipeline / bare time (median ratio)", median(ratios)),
            ("  ratio p10 – p90", f"{percentile(ratios, 10):.3f} – {percentile(ratios, 90):.3f}"),
            ("pipeline overhead (ms/image)", (median(t_pipe) - median(t_bare)) / BATCH * 1e3),
            ("noise: bare batch time p90 / p10", percentile(t_bare, 90) / percentile(t_bare, 10))]
    rows += [(f"  step: {k} (ms/image)", v) for k, v in step_ms.items()]
    data = {"images": n, "passes": rounds, "batch_size": BATCH, "backbone": bb.id,
            "backbone_load_s": load_s,
            "batch_s": {"bare": t_bare, "whole": t_whole, "unfolded": t_unfolded, "pipeline_cold": t_pipe,
                        "pipeline_hits": t_hits},
            "one_call_s": {"as_chosen": t_inline, "reading_thread": t_background},
            "images_per_s": {"bare": ips(t_bare), "unfolded": ips(t_unfolded), "pipeline_cold": ips(t_pipe),
                             "pipeline_hits": ips(t_hits)},
            "pipeline_over_bare_median": median(ratios), "unfolded_over_folded_median": median(speedups),
            "step_ms_per_image": step_ms}
    report("features", rows, data, started, quick)


if __name__ == "__main__":
    main()
