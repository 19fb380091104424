"""`spom label`: P(success), the decision and the operating point of every episode of a dataset
(labelled or not), one row an episode, JSON lines or Parquet, resumable; --shard and --ray."""

from __future__ import annotations

import time

from spom.cli.common import (cache_dir, checkpoint_inputs, dataset_args, operating_point_arg, output_file, read_data,
                             refuse_overwriting_inputs, runtime_args)
from spom.cli.features import check_pass_args, pass_args, ray_options, selection, shard_note


def register(sub) -> None:
    la = sub.add_parser("label", help="P(success) and the decision for every episode of a dataset, one row each")
    la.add_argument("--checkpoint", required=True, help="checkpoint or run folder, or a Hugging Face repo id")
    dataset_args(la)
    la.add_argument("--out", required=True,
                    help="FILE.jsonl (JSON lines) or FILE.parquet; FILE.parts/ beside it holds the rows by chunk "
                         "(what a rerun resumes from)")
    pass_args(la)
    operating_point_arg(la)
    runtime_args(la)
    la.set_defaults(func=run)


def run(a) -> None:
    from spom.features.cache import FeatureCache
    from spom.passes.label import out_format, parts_dir
    from spom.predict import Predictor

    shard = check_pass_args(a)
    out = output_file("--out", a.out)
    out_format(out)  # a wrong suffix, or Parquet without pyarrow, before any work
    refuse_overwriting_inputs({"--out": [out, parts_dir(out)]}, [a.data, *checkpoint_inputs(a.checkpoint)])
    # with --ray the actors hold the model on their devices; the driver's copy gives the job's
    # identity and the backbones' ids, on its CPU
    pred = Predictor.load(a.checkpoint, "cpu" if a.ray is not None else a.device, a.precision, a.operating_point)
    ds = read_data(a)
    universe, chunks, mine = selection(a, ds, shard)
    cache = FeatureCache(cache_dir(a))
    started = time.perf_counter()
    if a.ray is None:
        from spom.passes.label import label_pass

        done = label_pass(pred, chunks, mine, universe, out, cache, a.batch)
    else:
        from spom.passes.ray_pipeline import label_pass_ray

        done = label_pass_ray(pred, a.checkpoint, chunks, mine, universe, out, cache.root, a.batch, a.device,
                              ray_options(a))
    seconds = time.perf_counter() - started
    for name, c in done["features"].items():
        print(f"features {name}: {c.line()}")
    where = shard_note(a.shard, mine, len(chunks))
    print(f"labelled {done['episodes']} episodes{where} in {seconds:.1f} s ({done['computed']} chunks computed, "
          f"{done['kept']} kept from an earlier run); operating point {pred.operating_point.name} "
          f"(threshold {pred.threshold:.4f}); wrote {out}")
