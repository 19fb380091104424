"""`spom features`: every frozen feature (and narrative) a preset needs, into the feature cache,
ahead of `spom train` / `spom eval`; --shard and --ray for datasets that outgrow one process."""

from __future__ import annotations

import time

from spom.cli.common import (at_least, cache_dir, dataset_args, output_file, read_data, refuse_overwriting_inputs,
                             runtime_args, split_csv)
from spom.cli.train import chosen_preset, preset_args
from spom.errors import SpomError


def register(sub) -> None:
    fe = sub.add_parser("features", help="compute every frozen feature a preset needs into the cache, ahead of train")
    dataset_args(fe)
    preset_args(fe)
    pass_args(fe)
    fe.add_argument("--frames", action="store_true",
                    help="also each episode's frames/ (what train's stream confirm and eval --video read)")
    fe.add_argument("--report", default=None, help="also write the counts as JSON to this file")
    runtime_args(fe)
    # chosen_preset (cli/train.py) also reads train's ablation flags; features takes --set only
    fe.set_defaults(func=run, slots=None, sr=None, unfreeze=None, epochs=None, attention=None, backbone_lr=None)


def pass_args(q) -> None:
    """What both dataset-scale passes (features, label) take: splits, shard, chunk size, Ray."""
    q.add_argument("--splits", default=None, help="comma-separated splits (default: every split of the dataset)")
    q.add_argument("--shard", default=None, metavar="I/N",
                   help="only shard I of N (from 0): a contiguous slice of the selected episodes in dataset "
                        "order, so N runs (a SLURM array, a shell loop) cover each episode once (default: all)")
    q.add_argument("--batch", type=int, default=64, metavar="N",
                   help="episodes a chunk: the unit of memory, of resuming and of a model call (default: %(default)s)")
    q.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run as a Ray Data pipeline: no ADDRESS starts a local Ray; 'auto' or host:port joins "
                        "a cluster (pip install 'spom[ray]')")
    q.add_argument("--ray-cpus", type=int, default=None, metavar="N",
                   help="CPUs of the local Ray started without ADDRESS (default: all)")
    q.add_argument("--ray-actors", type=int, default=None, metavar="N",
                   help="actors a stage, each holding a backbone or the model on one GPU, else on --threads CPUs "
                        "(default: one a GPU where the cluster has GPUs, else one per --threads CPUs; --threads "
                        "defaults to 1 with --ray)")


def check_pass_args(a) -> tuple[int, int]:
    """The checked --shard (as (I, N)), --batch and --ray-* values, before any work."""
    from spom.passes.shard import parse_shard

    at_least("--batch", a.batch, 1)
    for flag, value in (("--ray-cpus", a.ray_cpus), ("--ray-actors", a.ray_actors)):
        if value is not None:
            at_least(flag, value, 1)
            if a.ray is None:
                raise SpomError(f"{flag}: only with --ray")
    if a.ray is not None:
        from spom.passes.ray_pipeline import import_ray

        import_ray()  # not installed: one line now, not after loading the models
    return parse_shard(a.shard)


def selection(a, ds, shard: tuple[int, int]) -> tuple[list, list, range]:
    """(every selected episode, their chunks, this shard's chunk indices); no episode at all is
    an error, an empty shard (N above the number of chunks) is not."""
    from spom.passes.shard import chunked, selected_episodes, shard_range

    universe = selected_episodes(ds, split_csv(a.splits))
    if not universe:
        raise SpomError(f"{a.data}: no episodes in splits {a.splits or ', '.join(ds.splits) or '(none)'}")
    chunks = chunked(universe, a.batch)
    return universe, chunks, shard_range(len(chunks), *shard)


def shard_note(spec, mine: range, n_chunks: int) -> str:
    if spec is None:
        return ""
    held = f"chunks {mine.start}-{mine.stop - 1}" if mine else "no chunk"
    return f" (shard {spec}: {held} of {n_chunks})"


def ray_options(a):
    from spom.passes.ray_pipeline import RayOptions

    return RayOptions(address=a.ray, cpus=a.ray_cpus, actors=a.ray_actors, threads=a.threads)


def run(a) -> None:
    from spom.device import resolve_device
    from spom.experiment import resolve_representation
    from spom.features.cache import FeatureCache
    from spom.representation.pool import BackbonePool

    shard = check_pass_args(a)
    if a.report:
        report = output_file("--report", a.report)
        refuse_overwriting_inputs({"--report": [report]}, [a.data])
    preset = chosen_preset(a)
    device = resolve_device(a.device) if a.ray is None else a.device  # Ray: the actors' devices
    ds = read_data(a)
    preset = resolve_representation(preset, ds)  # as train: NR only with narratives to embed
    universe, chunks, mine = selection(a, ds, shard)
    mine_chunks = [chunks[k] for k in mine]
    cache = FeatureCache(cache_dir(a))
    started = time.perf_counter()
    if a.ray is None:
        from spom.passes.features import features_pass

        pool = BackbonePool(preset.representation, preset.train.unfreeze, device=device, precision=a.precision)
        counts = features_pass(pool, mine_chunks, cache, universe, a.frames)
    else:
        from spom.passes.ray_pipeline import features_pass_ray

        counts = features_pass_ray(preset.representation, preset.train.unfreeze, mine_chunks, universe, cache.root,
                                   a.frames, device, a.precision, ray_options(a))
    seconds = time.perf_counter() - started
    for name, c in counts.items():
        print(f"{name}: {c.line()}")
    n = sum(len(c) for c in mine_chunks)
    where = shard_note(a.shard, mine, len(chunks))
    print(f"features of {n} episodes{where} in {cache.root} ({seconds:.1f} s)")
    if a.report:
        from spom.atomic import atomic_write_json

        atomic_write_json(report, {"preset": preset.name, "data": str(a.data), "cache": str(cache.root),
                                   "splits": split_csv(a.splits) or list(ds.splits), "shard": a.shard,
                                   "batch": a.batch, "ray": a.ray, "episodes": n, "seconds": round(seconds, 2),
                                   "backbones": {name: vars(c) for name, c in counts.items()}})
        print(f"wrote {report}")
