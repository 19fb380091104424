"""Both passes as Ray Data pipelines (`--ray [ADDRESS]`; the optional `spom[ray]` extra, imported
only here and only when called).

Features: one pipeline over the units of passes/features.py (each image backbone's chunks of
image paths, the narrator's chunks of episodes, each text backbone's chunks of distinct texts).
A CPU task reads an image unit's images, looks them up in the cache and decodes those missing
(features.read_images); actors holding the backbones (and the narrator) encode them into the
cache (features.encode_images, encode_texts, narrate_chunk). Label: that pipeline for the
checkpoint's representation on the chunks not labelled yet, then actors holding the model, each
writing its chunk's part file (passes/label.py); the driver combines the parts. The units, the
order within a unit and the functions are the single-process pass's, so the cache entries and
the label file are the same bytes (at the same torch thread count: `--threads`, 1 an actor by
default).

Actors take one GPU each where the cluster has GPUs (decoding then runs in CPU tasks feeding
them); on a cluster of CPUs they take `--threads` CPUs each, and Ray Data fuses the decoding into
them (the same CPUs would do both). An actor makes a model on first use, so a unit whose items
are all cached loads nothing. Ray restarts an actor that dies and retries its unit; cache
entries and parts are written atomically, so a retry, or a rerun after a kill, finds whole files
only and redoes nothing that was written. The cache folder (and the label output) must be one
every node sees, and spom installed on every node.
"""

from __future__ import annotations

import functools
import json
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from spom.errors import SpomError
from spom.passes.features import (Counts, Plan, encode_images, encode_texts, image_units, narrate_chunk,
                                  read_images)


@dataclass
class RayOptions:
    address: str  # "" starts a local Ray; "auto" or host:port joins a running cluster
    cpus: int | None = None  # of a local Ray (default: all)
    actors: int | None = None  # a stage (default: one a GPU, else one per `threads` CPUs)
    threads: int | None = None  # torch threads an actor (default 1)


def import_ray():
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError:
        raise SpomError("--ray needs Ray: pip install 'spom[ray]'") from None
    return ray


@contextmanager
def ray_session(options: RayOptions):
    """Ray, started (local) or joined (ADDRESS) for the pass and shut down after it; a session
    the caller has open already (a notebook, the tests) is used and left running."""
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    try:
        if options.address:
            ray.init(address=options.address)
        else:
            ray.init(num_cpus=options.cpus, include_dashboard=False)
    except (ConnectionError, RuntimeError, ValueError) as e:
        where = options.address or "(a local Ray)"
        raise SpomError(f"--ray {where}: cannot start or join Ray ({str(e).splitlines()[0]})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


@dataclass
class Placement:
    device: str  # what an actor gives torch: "cuda" (Ray makes its one GPU visible) or "cpu"
    actors: int
    remote: dict  # an actor's resources
    threads: int


def placement(ray, device: str, options: RayOptions) -> Placement:
    have = ray.cluster_resources()
    gpus, cpus = int(have.get("GPU", 0)), max(1, int(have.get("CPU", 1)))
    want = (device or "auto").strip().lower()
    if want.startswith("cuda") and not gpus:
        raise SpomError(f"--device {device}: the Ray cluster has no GPU")
    if want not in ("auto", "cpu") and not want.startswith("cuda"):
        raise SpomError(f"--device {device}: Ray actors run on CUDA GPUs or CPUs (auto, cpu, cuda)")
    threads = options.threads or 1
    if gpus and want != "cpu":
        return Placement("cuda", options.actors or gpus, {"num_gpus": 1, "num_cpus": 1}, threads)
    return Placement("cpu", options.actors or max(1, cpus // threads), {"num_cpus": threads}, threads)


def _actors(ray, place: Placement, rows: int) -> dict:
    return {"compute": ray.data.ActorPoolStrategy(size=max(1, min(place.actors, rows))), **place.remote}


def _dataset(ray, rows: list[dict]):
    """One row a block, so that the rows spread over the actors."""
    return ray.data.from_items(rows, override_num_blocks=len(rows))


def feature_units(pool, chunks, universe, frames: bool) -> list[dict]:
    """The features pass's units (features.py), as JSON rows: each image backbone's chunks of
    image paths, the narrator's chunks of episodes, each text backbone's chunks of texts."""
    from spom.features.extract import cache_id

    plan, rows = Plan.of(pool), []
    for name in plan.images:
        bid = cache_id(pool.get(name), pool.precision)
        rows += [{"kind": "image", "name": name, "bid": bid, "paths": u} for u in image_units(chunks, frames)]
    if plan.narrator:
        rows += [{"kind": "narrate", "narrator": plan.narrator, "nr": plan.nr, "before": [str(e.before) for e in c],
                  "after": [str(e.after) for e in c], "instruction": [e.instruction for e in c]}
                 for c in chunks]
    for name, units in plan.text_units(chunks, universe).items():
        rows += [{"kind": "text", "name": name, "texts": unit} for unit in units]
    return [{"unit": json.dumps(r, ensure_ascii=False)} for r in rows]


def _user_errors(fn):
    """A SpomError (an unreadable image, a checkpoint a node cannot load) becomes the row's
    `error`, which the driver raises as the one line it is: Ray would wrap it in its traceback."""
    @functools.wraps(fn)
    def call(*args, **kwargs):
        try:
            return {**fn(*args, **kwargs), "error": ""}
        except SpomError as e:
            return {"error": str(e)}
    return call


def _rows(ds):
    """Runs the pipeline (with Ray Data's progress), yielding its rows; a row's error, raised."""
    for row in ds.iter_rows():
        if row.get("error"):
            raise SpomError(row["error"])
        yield row


@_user_errors
def read_unit(row: dict, cache_root: str, shapes: dict) -> dict:
    """CPU task: an image unit's batches to compute, decoded, flattened into Arrow columns (raw
    pixel bytes, their shapes, missing flags, batch sizes); other units pass through."""
    from spom.features.cache import FeatureCache

    unit = json.loads(row["unit"])
    batches, found = [], Counts()
    if unit["kind"] == "image":
        batches, found = read_images(FeatureCache(cache_root), unit["bid"], shapes[unit["bid"]], unit.pop("paths"))
    items = [item for batch in batches for item in batch]
    return {"unit": json.dumps(unit, ensure_ascii=False), "sizes": [len(b) for b in batches],
            "keys": [k for k, _, _ in items], "pixels": [rgb.tobytes() for _, rgb, _ in items],
            "dims": [list(rgb.shape) for _, rgb, _ in items], "missing": [m for _, _, m in items],
            "found": json.dumps(asdict(found))}


def _batches(row: dict) -> list:
    """read_unit's columns back into its batches of (key, RGB array, missing)."""
    items = [(str(k), np.frombuffer(b, np.uint8).reshape([int(x) for x in d]).copy(), bool(m))
             for k, b, d, m in zip(row["keys"], row["pixels"], row["dims"], row["missing"])]
    out, at = [], 0
    for size in row["sizes"]:
        out.append(items[at:at + int(size)])
        at += int(size)
    return out


class FeatureWorker:
    """An actor holding the representation's backbones (and narrator), each made on first use
    (within named_by_checkpoint when a checkpoint names them), torch on `threads` threads."""

    def __init__(self, device: str, precision: str, cache_root: str, named_by: str | None, threads: int):
        from spom.features.cache import FeatureCache
        from spom.threads import set_threads

        set_threads(threads)
        self.device, self.precision, self.named_by = device, precision, named_by
        self.cache = FeatureCache(cache_root)
        self._made, self._narrator = {}, None

    def backbone(self, name: str):
        if name not in self._made:
            from spom.backbones import create_backbone
            from spom.backbones.registry import named_by_checkpoint

            with named_by_checkpoint(self.named_by):
                self._made[name] = create_backbone(name).to(self.device)
        return self._made[name]

    def narrator(self, spec: str):
        if self._narrator is None:
            from spom.narration import create_narrator

            self._narrator = create_narrator(spec, device=self.device)
        return self._narrator

    def __call__(self, row: dict) -> dict:
        if row.get("error"):  # read_unit's
            return {"error": row["error"]}
        return self._encode(row)

    @_user_errors
    def _encode(self, row: dict) -> dict:
        unit = json.loads(row["unit"])
        if unit["kind"] == "image":
            c, batches = Counts(**json.loads(row["found"])), _batches(row)
            if batches:
                c.computed += encode_images(self.backbone(unit["name"]), batches, self.cache, self.precision)
            done = {unit["name"]: c}
        elif unit["kind"] == "text":
            done = {unit["name"]: encode_texts(self.backbone(unit["name"]), unit["texts"], self.cache, self.precision)}
        else:
            done = narrate_chunk(self.narrator(unit["narrator"]), {n: self.backbone(n) for n in unit["nr"]},
                                 unit["before"], unit["after"], unit["instruction"], self.cache, self.precision)
        return {"counts": json.dumps({name: asdict(c) for name, c in done.items()})}


def features_stage(ray, pool, chunks, universe, cache_root, frames: bool, place: Placement,
                   named_by: str | None = None) -> dict[str, Counts]:
    """Every unit of the features pass (features_pass's arguments) in one pipeline (the actors
    start once), into the cache. pool (in the driver) gives each image backbone's cache id and
    output shapes."""
    from spom.features.extract import cache_id, stored_shapes

    counts: dict[str, Counts] = {}
    rows = feature_units(pool, chunks, universe, frames) if chunks else []
    if not rows:
        return counts
    shapes = {cache_id(pool.get(n), pool.precision): stored_shapes(pool.get(n)) for n in Plan.of(pool).images}
    ds = _dataset(ray, rows).map(read_unit, fn_kwargs={"cache_root": str(cache_root), "shapes": shapes}, num_cpus=1)
    ds = ds.map(FeatureWorker, fn_constructor_kwargs={
        "device": place.device, "precision": pool.precision, "cache_root": str(cache_root), "named_by": named_by,
        "threads": place.threads}, **_actors(ray, place, len(rows)))
    for row in _rows(ds):
        for name, c in json.loads(row["counts"]).items():
            counts.setdefault(name, Counts()).add(c)
    return counts


def features_pass_ray(rep, fine_tuned, chunks, universe, cache_root, frames: bool, device: str,
                      precision: str, options: RayOptions) -> dict[str, Counts]:
    """`spom features --ray`: the driver makes each backbone once (on its CPU) for its id."""
    from spom.representation.pool import BackbonePool

    pool = BackbonePool(rep, fine_tuned, device="cpu", precision=precision)
    with ray_session(options) as ray:
        return features_stage(ray, pool, chunks, universe, cache_root, frames, placement(ray, device, options))


# --- label ---

def episode_json(e) -> str:
    return json.dumps({"id": e.id, "instruction": e.instruction, "before": str(e.before), "after": str(e.after),
                       "label": e.label, "split": e.split, "extra": e.extra}, ensure_ascii=False)


def episode_from_json(text: str):
    from spom.data.episode import Episode

    d = json.loads(text)
    return Episode(d["id"], d["instruction"], Path(d["before"]), Path(d["after"]), d["label"], d["split"], d["extra"])


class Labeller:
    """The model in an actor (loaded on first use): a chunk's rows into its part file."""

    def __init__(self, checkpoint: str, device: str, precision: str, operating_point: str, out: str, job: dict,
                 cache_root: str, threads: int):
        from spom.features.cache import FeatureCache
        from spom.passes.label import Parts
        from spom.threads import set_threads

        set_threads(threads)
        self.load = (checkpoint, device, precision, operating_point)
        self.pred = None
        self.parts = Parts(out, job)
        self.cache = FeatureCache(cache_root)

    @_user_errors
    def __call__(self, row: dict) -> dict:
        from spom.passes.label import label_rows
        from spom.predict import Predictor

        if self.pred is None:
            self.pred = Predictor.load(*self.load)
        episodes = [episode_from_json(t) for t in row["episodes"]]
        self.parts.write(int(row["chunk"]), label_rows(self.pred, episodes, self.cache))
        return {"rows": len(episodes)}


def label_pass_ray(pred, checkpoint, chunks, mine, universe, out, cache_root, batch: int, device: str,
                   options: RayOptions) -> dict:
    """`spom label --ray`: label.label_pass on Ray. pred: the driver's Predictor (the job's
    identity, the backbones' ids); the actors load the checkpoint themselves."""
    from spom.passes.label import Parts, combine, job_identity, out_format, pending_chunks

    fmt = out_format(out)
    job = job_identity(pred, chunks, mine, batch)
    parts = Parts(out, job)
    parts.open()
    todo = pending_chunks(parts, chunks, mine)
    counts = {}
    if todo:
        with ray_session(options) as ray:
            place = placement(ray, device, options)
            counts = features_stage(ray, pred.pool, [chunks[k] for k in todo], universe, cache_root, False, place,
                                    named_by=pred.model.checkpoint)
            ds = _dataset(ray, [{"chunk": k, "episodes": [episode_json(e) for e in chunks[k]]} for k in todo])
            ds = ds.map(Labeller, fn_constructor_kwargs={
                "checkpoint": str(checkpoint), "device": place.device, "precision": pred.precision,
                "operating_point": pred.operating_point.name, "out": str(out), "job": job,
                "cache_root": str(cache_root), "threads": place.threads}, **_actors(ray, place, len(todo)))
            for _ in _rows(ds):
                pass
        lost = [k for k in todo if not parts.done(k, chunks[k])]
        if lost:
            raise SpomError(f"{parts.dir}: the Ray pass left {len(lost)} chunks unwritten; run it again")
    combine(parts, mine, out, fmt)
    return {"episodes": sum(len(chunks[k]) for k in mine), "chunks": len(mine), "computed": len(todo),
            "kept": len(mine) - len(todo), "features": counts}
