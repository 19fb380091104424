"""Writers of the real robot-data formats, for tests and benchmarks: TFRecord files of
tf.train.Example messages, an RLDS/TFDS folder as Open X-Embodiment ships RT-1
(fractal20220817_data 0.1.0), and a LeRobot dataset (v2.1 or v3.0, parquet + mp4). Each episode
is {"instruction": str, "rewards": [...], "frames": [HxWx3 uint8]}.
"""

from __future__ import annotations

import io
import json
import struct
from fractions import Fraction
from pathlib import Path

import numpy as np
from PIL import Image

from spom.data.tfrecord import masked_crc32c, read_record_at

RT1 = "fractal20220817_data"


# --- TFRecord and tf.train.Example, the wire format spom.data.tfrecord reads -------------------

def frame_record(data: bytes) -> bytes:
    length = struct.pack("<Q", len(data))
    return (length + struct.pack("<I", masked_crc32c(length)) + data
            + struct.pack("<I", masked_crc32c(data)))


def write_records(path, records) -> None:
    """Write byte strings as a TFRecord file."""
    Path(path).write_bytes(b"".join(frame_record(r) for r in records))


def iter_records(path):
    """Yield (byte offset, record bytes) for each record of a TFRecord file."""
    with open(path, "rb") as f:
        index = 0
        while True:
            offset = f.tell()
            data = read_record_at(f, f"{path}: record {index}")
            if data is None:
                return
            yield offset, data
            index += 1


def _encode_varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _len_field(number: int, payload: bytes) -> bytes:
    return _encode_varint(number << 3 | 2) + _encode_varint(len(payload)) + payload


def example_bytes(features: dict) -> bytes:
    """Serialize a tf.train.Example. Values: a list of bytes (bytes_list), or a numpy array /
    list of numbers: floating → float_list, integer or bool → int64_list."""
    entries = []
    for key, values in features.items():
        if isinstance(values, (list, tuple)) and values and isinstance(values[0], (bytes, str)):
            items = b"".join(_len_field(1, v.encode() if isinstance(v, str) else v) for v in values)
            feature = _len_field(1, items)
        else:
            a = np.asarray(values).ravel()
            if np.issubdtype(a.dtype, np.floating):
                feature = _len_field(2, _len_field(1, a.astype("<f4").tobytes()))
            else:
                packed = b"".join(_encode_varint(int(x)) for x in a.astype(np.int64))
                feature = _len_field(3, _len_field(1, packed))
        entries.append(_len_field(1, _len_field(1, key.encode()) + _len_field(2, feature)))
    return _len_field(1, b"".join(entries))


def jpeg(rgb: np.ndarray, quality: int = 95) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def frame(rng: np.random.Generator, color, h: int = 256, w: int = 320) -> np.ndarray:
    """A smooth frame of one dominant colour, with a gradient and mild noise."""
    ramp = np.linspace(-30, 30, w)[None, :, None]
    img = np.asarray(color, dtype=np.float64)[None, None, :] + ramp + rng.normal(0, 4, (h, w, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


# --- RLDS (TFDS) ---------------------------------------------------------------------------------

def _tensor(shape, dtype):
    return {"pythonClassName": "tensorflow_datasets.core.features.tensor_feature.Tensor",
            "tensor": {"shape": {"dimensions": [str(s) for s in shape]} if shape else {},
                       "dtype": dtype, "encoding": "none"}}


def _dict(features: dict) -> dict:
    return {"pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
            "featuresDict": {"features": features}}


def rt1_features(h: int = 256, w: int = 320) -> dict:
    """features.json of fractal20220817_data (the features spom reads, and a few it skips)."""
    image = {"pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
             "image": {"shape": {"dimensions": [str(h), str(w), "3"]}, "dtype": "uint8",
                       "encodingFormat": "jpeg"}}
    step = _dict({
        "action": _dict({"world_vector": _tensor([3], "float32"),
                         "terminate_episode": _tensor([3], "int32")}),
        "is_first": _tensor([], "bool"), "is_last": _tensor([], "bool"),
        "is_terminal": _tensor([], "bool"),
        "observation": _dict({"image": image,
                              "natural_language_embedding": _tensor([512], "float32"),
                              "natural_language_instruction": _tensor([], "string")}),
        "reward": {**_tensor([], "float32"),
                   "pythonClassName": "tensorflow_datasets.core.features.scalar.Scalar"},
    })
    return _dict({"steps": {"pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
                            "sequence": {"feature": step, "length": "-1"}}})


def rt1_example(ep: dict) -> bytes:
    n = len(ep["frames"])
    terminal = [0] * (n - 1) + [1]
    return example_bytes({
        "steps/observation/image": [jpeg(f) for f in ep["frames"]],
        "steps/observation/natural_language_instruction": [ep["instruction"].encode()] * n,
        "steps/observation/natural_language_embedding": np.zeros(512 * n, np.float32),
        "steps/action/world_vector": np.zeros(3 * n, np.float32),
        "steps/action/terminate_episode": np.zeros(3 * n, np.int64),
        "steps/reward": np.asarray(ep["rewards"], np.float32),
        "steps/is_first": np.asarray([1] + [0] * (n - 1)),
        "steps/is_last": np.asarray(terminal),
        "steps/is_terminal": np.asarray(terminal),
    })


def write_rlds(root, episodes: list[dict], shards: int = 2) -> Path:
    """<root>/fractal20220817_data/0.1.0/ with features.json, dataset_info.json and shards."""
    folder = Path(root) / RT1 / "0.1.0"
    folder.mkdir(parents=True, exist_ok=True)
    parts = [episodes[i::shards] for i in range(shards)]  # TFDS order: shard by shard
    lengths = []
    for i, part in enumerate(parts):
        write_records(folder / f"{RT1}-train.tfrecord-{i:05d}-of-{shards:05d}",
                      (rt1_example(ep) for ep in part))
        lengths.append(str(len(part)))
    (folder / "features.json").write_text(json.dumps(rt1_features(*episodes[0]["frames"][0].shape[:2])))
    (folder / "dataset_info.json").write_text(json.dumps({
        "name": RT1, "version": "0.1.0", "fileFormat": "tfrecord", "moduleName": RT1,
        "splits": [{"name": "train", "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
                    "shardLengths": lengths, "numBytes": "0"}]}))
    return folder


def rlds_order(episodes: list, shards: int = 2) -> list:
    """The episodes in the order write_rlds stores them (source episode numbers)."""
    return [ep for i in range(shards) for ep in episodes[i::shards]]


# --- LeRobot -------------------------------------------------------------------------------------

def _png(rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def encode_mp4(path: Path, frames: list[np.ndarray], fps: int) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"crf": "18", "g": "4"}  # keyframe every 4 frames: seeking is exercised
        for i, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts, vf.time_base = i, Fraction(1, fps)
            out.mux(stream.encode(vf))
        out.mux(stream.encode())


def write_lerobot(root, episodes: list[dict], version: str = "v2.1", fps: int = 10,
                  camera: str = "observation.images.image", reward_column: str | None = "next.reward",
                  success_field: str | None = None, images_in_parquet: bool = False) -> Path:
    """A LeRobot dataset: frame rows with episode_index, frame_index, timestamp, task_index,
    index, next.done and the reward column; one mp4 per episode (v2.1) or one for all (v3.0),
    or (images_in_parquet) an "image" feature: PNG bytes in the frame rows, no video."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    tasks = sorted({ep["instruction"] for ep in episodes})
    h, w = episodes[0]["frames"][0].shape[:2]
    v3 = version.startswith("v3")
    features = {camera: {"dtype": "image" if images_in_parquet else "video", "shape": [h, w, 3],
                         "names": ["height", "width", "channel"],
                         "info": {"video.fps": fps, "video.codec": "h264"}},
                "observation.state": {"dtype": "float32", "shape": [2], "names": None},
                "timestamp": {"dtype": "float32", "shape": [1], "names": None},
                "frame_index": {"dtype": "int64", "shape": [1], "names": None},
                "episode_index": {"dtype": "int64", "shape": [1], "names": None},
                "index": {"dtype": "int64", "shape": [1], "names": None},
                "task_index": {"dtype": "int64", "shape": [1], "names": None},
                "next.done": {"dtype": "bool", "shape": [1], "names": None}}
    if reward_column:
        features[reward_column] = {"dtype": "float32", "shape": [1], "names": None}
    rows, metas, index, all_frames = [], [], 0, []
    for e, ep in enumerate(episodes):
        n = len(ep["frames"])
        table = {"observation.state": [[0.0, 0.0]] * n,
                 "timestamp": [np.float32(i / fps) for i in range(n)],
                 "frame_index": list(range(n)), "episode_index": [e] * n,
                 "index": list(range(index, index + n)),
                 "task_index": [tasks.index(ep["instruction"])] * n,
                 "next.done": [False] * (n - 1) + [True]}
        if reward_column:
            table[reward_column] = [float(r) for r in ep["rewards"]]
        if images_in_parquet:  # as Hugging Face datasets stores an Image feature
            table[camera] = [{"bytes": _png(f), "path": None} for f in ep["frames"]]
        meta = {"episode_index": e, "tasks": [ep["instruction"]], "length": n}
        if success_field:
            meta[success_field] = bool(max(ep["rewards"]) == 1)
        if v3:
            meta.update({"data/chunk_index": 0, "data/file_index": 0, "dataset_from_index": index,
                         "dataset_to_index": index + n, f"videos/{camera}/chunk_index": 0,
                         f"videos/{camera}/file_index": 0,
                         f"videos/{camera}/from_timestamp": len(all_frames) / fps,
                         f"videos/{camera}/to_timestamp": (len(all_frames) + n) / fps})
            rows.append(table)
            all_frames += ep["frames"]
        else:
            path = root / f"data/chunk-000/episode_{e:06d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.table(table), path)
            if not images_in_parquet:
                encode_mp4(root / f"videos/chunk-000/{camera}/episode_{e:06d}.mp4", ep["frames"], fps)
        metas.append(meta)
        index += n
    info = {"codebase_version": version, "robot_type": "google_robot", "fps": fps,
            "total_episodes": len(episodes), "total_frames": index, "total_tasks": len(tasks),
            "chunks_size": 1000, "splits": {"train": f"0:{len(episodes)}"}, "features": features}
    if v3:
        info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
        merged = {k: [v for t in rows for v in t[k]] for k in rows[0]}
        (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(merged), root / "data/chunk-000/file-000.parquet")
        encode_mp4(root / f"videos/{camera}/chunk-000/file-000.mp4", all_frames, fps)
        (root / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(metas), root / "meta/episodes/chunk-000/file-000.parquet")
        pq.write_table(pa.table({"task_index": list(range(len(tasks))), "__index_level_0__": tasks}),
                       root / "meta/tasks.parquet")
    else:
        info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        info["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        (root / "meta/episodes.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metas))
        (root / "meta/tasks.jsonl").write_text(
            "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks)))
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))
    return root
