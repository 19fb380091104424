"""Prediction latency and throughput: a real offline-preset checkpoint, and the decoder alone.

End to end (images in, P(success) out, no feature cache, as robot code calls it):
    a checkpoint from train_run (offline preset, 1 epoch, small synthetic dataset, 224×224 JPEGs)
    cold     spom.load + the first predict, in fresh processes (backbone first use included)
    warm     repeated Predictor.predict at batch 1: p50 / p95; the same for the run's seed
             ensemble (RUN/ensemble: 3 seeds, one decoder pass each, the features shared)
    batch    Predictor.predict_many on 32 distinct samples: samples/s
Decoder alone (LambdaRepformer on random inputs of the real shapes, eval, inference_mode):
    offline preset (7×7 grid + pooled per image) and the paper-size decoder (d 512, 4+4 layers
    per stage, grid_pool=1: 196 grid + 1 pooled tokens per image), language 16 + 1 tokens;
    latency at batch 1 and batch 32, parameter counts; and a 3-seed ensemble of the offline
    decoder (SeedEnsemble: three decoder passes, their probabilities averaged) at batch 1.

    python benchmarks/bench_predict.py [--quick]
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import median, parse_args, percentile, report, synthetic_dataset, timed


def cold_child(run_dir: str, before: str, after: str) -> None:
    """Runs in a fresh process: import, load, first and second predict."""
    t0 = time.perf_counter()
    import spom
    import spom.predict  # noqa: F401  (torch and the spom modules a prediction needs)

    t_import = time.perf_counter() - t0
    load_s, pred = timed(spom.load, run_dir)
    first_s, _ = timed(pred.predict, "open the drawer", before, after)
    second_s, _ = timed(pred.predict, "open the drawer", before, after)
    print(json.dumps({"import_s": t_import, "load_s": load_s, "first_s": first_s, "second_s": second_s}))


def end_to_end(tmp: Path, quick: bool) -> tuple[list, dict]:
    from spom.data.layout import read_dataset
    from spom.experiment import train_run
    from spom.presets import get_preset
    import spom

    many_n = 8 if quick else 32
    counts = {"train": 8, "valid": 4} if quick else {"train": 32, "valid": 16}
    ds = read_dataset(synthetic_dataset(tmp / "data", counts))
    p = get_preset("offline")
    preset = dataclasses.replace(p, train=dataclasses.replace(p.train, epochs=1))
    train_run(ds, tmp / "run", preset, seeds=(0, 1, 2), cache_dir=tmp / "cache", progress=False)
    eps = ds.all_episodes()

    colds = []
    for _ in range(1 if quick else 3):
        cmd = [sys.executable, __file__, "--cold-child", str(tmp / "run"),
               str(eps[0].before), str(eps[0].after)]
        process_s, out = timed(subprocess.run, cmd, check=True, capture_output=True, text=True)
        colds.append({**json.loads(out.stdout.strip().splitlines()[-1]), "process_s": process_s})

    pred, ens = spom.load(tmp / "run"), spom.load(tmp / "run" / "ensemble")
    warm, warm_ens = [], []
    for m in (pred, ens):
        m.predict(eps[0].instruction, eps[0].before, eps[0].after)  # warm-up
    for e in (eps * 4)[:5 if quick else 40]:  # interleaved: the same machine load for both
        warm.append(timed(pred.predict, e.instruction, e.before, e.after)[0])
        warm_ens.append(timed(ens.predict, e.instruction, e.before, e.after)[0])
    batch = eps[:many_n]
    args = ([e.instruction for e in batch], [e.before for e in batch], [e.after for e in batch])
    pred.predict_many(*args)  # warm-up at this batch size
    many = [timed(pred.predict_many, *args)[0] for _ in range(1 if quick else 5)]

    pick = lambda k: median([c[k] for c in colds])  # noqa: E731
    rows = [("cold: whole process, start to exit (s)", pick("process_s")),
            ("cold: import spom.predict (s)", pick("import_s")), ("cold: spom.load (s)", pick("load_s")),
            ("cold: first predict after load (ms)", pick("first_s") * 1e3),
            ("cold: second predict (ms)", pick("second_s") * 1e3),
            ("warm predict, batch 1: p50 (ms)", percentile(warm, 50) * 1e3),
            ("warm predict, batch 1: p95 (ms)", percentile(warm, 95) * 1e3),
            ("warm predict, 3-seed ensemble, batch 1: p50 (ms)", percentile(warm_ens, 50) * 1e3),
            ("ensemble / single model, batch 1 p50", percentile(warm_ens, 50) / percentile(warm, 50)),
            (f"predict_many, {many_n} samples (samples/s)", many_n / median(many)),
            (f"predict_many, {many_n} samples (ms/sample)", median(many) / many_n * 1e3)]
    data = {"cold_runs": colds, "warm_batch1_s": warm, "predict_many_n": many_n, "predict_many_s": many,
            "warm_ensemble_batch1_s": warm_ens, "warm_p50_ms": percentile(warm, 50) * 1e3, "warm_p95_ms": percentile(warm, 95) * 1e3,
            "predict_many_samples_per_s": many_n / median(many)}
    return rows, data


def decoder_alone(quick: bool) -> tuple[list, dict]:
    import numpy as np
    import torch

    from spom.data.images import load_rgb
    from spom.model.repformer import LambdaRepformer
    from spom.presets import get_preset
    from spom.representation.assemble import build_features
    from spom.representation.pool import BackbonePool

    big = 2 if quick else 32
    img = np.zeros((224, 224, 3), np.uint8)
    rows, data = [], {}
    for preset in (get_preset("offline"), get_preset("paper-offline")):  # paper decoder, offline backbones
        rep = preset.representation.without_nr()
        # The real shapes, from the real feature path on one sample.
        layout = build_features(BackbonePool(rep), ["open the drawer"], [load_rgb(img)], [img], progress=False).layout
        image_shapes, text_shapes = layout.image_shapes(), layout.text_shapes()
        model = LambdaRepformer(preset.decoder, layout).eval()
        params = sum(p.numel() for p in model.parameters())
        n_lang = sum(t for t, _ in text_shapes.values())

        def inputs(b):
            feats = lambda sh: {s: torch.randn(b, t, d) for s, (t, d) in sh.items()}  # noqa: E731
            mask = torch.ones(b, n_lang, dtype=torch.bool)
            mask[:, 8:16] = False  # an 8-token instruction padded to 16; the pooled token is real
            return feats(image_shapes), feats(image_shapes), feats(text_shapes), mask

        lat = {}
        with torch.inference_mode():
            big_reps = 1 if quick else (3 if preset.name == "paper-offline" else 10)
            for b, reps in ((1, 5 if quick else 30), (big, big_reps)):
                x = inputs(b)
                model(*x)  # warm-up
                lat[b] = [timed(model, *x)[0] for _ in range(reps)]
        tokens = sum(t for t, _ in image_shapes.values())
        name = preset.name
        if name == "offline":
            from spom.model.ensemble import SeedEnsemble

            members = [LambdaRepformer(preset.decoder, layout).eval() for _ in range(3)]
            ens = SeedEnsemble.of(members, [1.0, 1.0, 1.0])
            x = inputs(1)
            with torch.inference_mode():
                ens(*x)  # warm-up
                single, three = [], []
                for _ in range(5 if quick else 30):  # interleaved: the same machine load for both
                    single.append(timed(model, *x)[0])
                    three.append(timed(ens, *x)[0])
            rows += [("decoder offline, 3-seed ensemble: batch 1 p50 (ms)", median(three) * 1e3),
                     ("decoder offline, ensemble / single, batch 1 p50", median(three) / median(single))]
            data["offline_ensemble_of_3"] = {"batch_1_s": three, "single_batch_1_s": single}
        rows += [(f"decoder {name}: parameters", f"{params:,}"),
                 (f"decoder {name}: tokens image / language", f"{tokens} / {n_lang}"),
                 (f"decoder {name}: batch 1 p50 (ms)", median(lat[1]) * 1e3),
                 (f"decoder {name}: batch {big} (ms/batch)", median(lat[big]) * 1e3),
                 (f"decoder {name}: batch {big} (ms/sample)", median(lat[big]) / big * 1e3)]
        data[name] = {"parameters": params, "image_shapes": image_shapes, "text_shapes": text_shapes,
                      "decoder": dataclasses.asdict(preset.decoder), "batch_1_s": lat[1],
                      f"batch_{big}_s": lat[big]}
    return rows, data


def main():
    if len(sys.argv) == 5 and sys.argv[1] == "--cold-child":
        return cold_child(*sys.argv[2:])
    args = parse_args(__doc__.splitlines()[0])
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="spom-bench-predict-") as tmp:
        rows, data = end_to_end(Path(tmp), args.quick)
    drows, ddata = decoder_alone(args.quick)
    report("predict", rows + drows, {"end_to_end": data, "decoder": ddata}, started, args.quick)


if __name__ == "__main__":
    main()
