"""LeRobot datasets (codebase v2.0 / v2.1 and v3.0) as a source of success-prediction episodes.

Layout, from `meta/info.json` ("codebase_version", "fps", "features", "data_path",
"video_path", "chunks_size"):
- v2.x: one parquet file per episode (`data/chunk-000/episode_000000.parquet`), one mp4 per
  episode and camera (`videos/chunk-000/<camera>/episode_000000.mp4`), `meta/tasks.jsonl`
  ({"task_index", "task"}) and `meta/episodes.jsonl` ({"episode_index", "tasks", "length"}).
- v3.0: many episodes per file (`data/chunk-000/file-000.parquet`,
  `videos/<camera>/chunk-000/file-000.mp4`), `meta/tasks.parquet` (task_index, the task text as
  the index), `meta/episodes/chunk-000/file-000.parquet` with each episode's `data/chunk_index`,
  `data/file_index`, `videos/<camera>/{chunk_index,file_index,from_timestamp}`.
Frame rows carry `episode_index`, `frame_index`, `timestamp`, `task_index` and, where recorded,
`next.reward`, `next.done`, `next.success`. Only the frames needed are decoded (PyAV seeks to
each one's timestamp); image-typed cameras (frames as PNG bytes in the parquet) work too.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spom.data.images import check_encoded
from spom.data.io import read_json, read_jsonl
from spom.data.recipe import SourceEpisode
from spom.errors import SpomError

# Where a success signal is looked for when none is named: frame columns (value at the last
# frame), then episode-level metadata fields.
FRAME_SUCCESS = ("next.success", "success", "is_success", "next.reward", "reward")
EPISODE_SUCCESS = ("success", "succeeded", "is_success")


def _need(module: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise SpomError(f"reading LeRobot datasets needs '{module.split('.')[0]}': "
                        "pip install 'spom[robot]'") from None


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except OSError:  # a name the file system cannot hold (too long): not there
        return False


def _index(value) -> int | None:
    """An integer field (episode_index, task_index, ...) as an int; None when it is not one."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        return int(value)
    return None


def _read_parquet(path: Path, columns=None):
    pq = _need("pyarrow.parquet")
    if not _is_file(path):
        raise SpomError(f"{path}: parquet file not found")
    try:
        return pq.read_table(path, columns=columns)
    except Exception as e:  # pyarrow raises ArrowInvalid, KeyError, OSError...
        raise SpomError(f"{path}: cannot read parquet ({str(e).splitlines()[0]})") from None


def as_label(value, where: str) -> bool:
    """A success signal → bool: booleans, or numbers that are exactly 0 or 1."""
    if isinstance(value, (list, tuple, np.ndarray)) and len(value) == 1:
        value = value[0]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, float, np.integer, np.floating)) and float(value) in (0.0, 1.0):
        return float(value) == 1.0
    raise SpomError(f"{where} is {value!r}, not a boolean or 0/1")


class LeRobotSource:
    """Episodes of a local LeRobot dataset, seen through one camera."""

    kind = "lerobot"

    def __init__(self, root, camera: str, success: str | None = None):
        self.root = root = Path(root)
        info_path = root / "meta" / "info.json"
        if not info_path.is_file():
            raise SpomError(f"{root}: no meta/info.json (not a LeRobot dataset folder)")
        self.info = info = read_json(info_path)
        if not isinstance(info, dict):
            raise SpomError(f"{info_path}: expected a JSON object")
        self.version = str(info.get("codebase_version", ""))
        if not self.version.startswith(("v2", "v3")):
            raise SpomError(f"{info_path}: codebase_version {self.version!r} is not supported "
                            "(v2.0, v2.1 or v3.0)")
        self.v3 = self.version.startswith("v3")
        self.features = info.get("features") or {}
        if not isinstance(self.features, dict):
            raise SpomError(f"{info_path}: 'features' is not an object")
        for key in ("data_path", "fps"):
            if key not in info:
                raise SpomError(f"{info_path}: missing '{key}'")
        cameras = sorted(k for k, f in self.features.items()
                         if isinstance(f, dict) and f.get("dtype") in ("video", "image"))
        if camera not in cameras:
            raise SpomError(f"{info_path}: no camera '{camera}' (cameras: {', '.join(cameras) or 'none'})")
        self.camera, self.is_video = camera, self.features[camera]["dtype"] == "video"
        if self.is_video and "video_path" not in info:
            raise SpomError(f"{info_path}: camera '{camera}' is a video but there is no 'video_path'")
        for key in ("data_path", "video_path") if self.is_video else ("data_path",):
            if not isinstance(info[key], str):
                raise SpomError(f"{info_path}: '{key}' is not a path template (got {info[key]!r})")
        camera_info = self.features[camera].get("info")
        fps = camera_info.get("video.fps", info["fps"]) if isinstance(camera_info, dict) else info["fps"]
        if not (isinstance(fps, (int, float)) and not isinstance(fps, bool) and 0 < fps < float("inf")):
            raise SpomError(f"{info_path}: fps {fps!r} is not a positive number")
        self.fps = float(fps)
        self.chunks_size = _index(info.get("chunks_size", 1000))
        if self.chunks_size is None or self.chunks_size < 1:
            raise SpomError(f"{info_path}: 'chunks_size' {info.get('chunks_size')!r} is not a positive integer")
        self.tasks = self._tasks()
        self.episodes = self._episodes()
        self._by_index = {int(e["episode_index"]): e for e in self.episodes}
        self.success = self._success_signal(success)
        self._table_cache: tuple[Path, object] | None = None

    # --- metadata -------------------------------------------------------------------------

    def _tasks(self) -> dict[int, str]:
        meta = self.root / "meta"
        if (meta / "tasks.parquet").is_file():
            table = _read_parquet(meta / "tasks.parquet").to_pydict()
            text_col = next((c for c in ("task", "__index_level_0__") if c in table), None)
            if "task_index" not in table or text_col is None:
                raise SpomError(f"{meta / 'tasks.parquet'}: expected columns task_index and task")
            pairs, where = list(zip(table["task_index"], table[text_col])), meta / "tasks.parquet"
        elif (meta / "tasks.jsonl").is_file():
            rows, where = read_jsonl(meta / "tasks.jsonl"), meta / "tasks.jsonl"
            if not all(isinstance(r, dict) and "task_index" in r and "task" in r for r in rows):
                raise SpomError(f"{where}: each line needs task_index and task")
            pairs = [(r["task_index"], r["task"]) for r in rows]
        else:
            raise SpomError(f"{meta}: no tasks table (tasks.parquet or tasks.jsonl)")
        bad = next((i for i, _ in pairs if _index(i) is None), False)
        if bad is not False:
            raise SpomError(f"{where}: task_index {bad!r} is not an integer")
        return {_index(i): str(t) for i, t in pairs}

    def _episodes(self) -> list[dict]:
        meta = self.root / "meta"
        if self.v3:
            files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
            if not files:
                raise SpomError(f"{meta / 'episodes'}: no episode metadata parquet files")
            rows = []
            for f in files:
                table = _read_parquet(f)
                keep = [c for c in table.column_names if not c.startswith("stats/")]
                rows += table.select(keep).to_pylist()
        else:
            path = meta / "episodes.jsonl"
            if not path.is_file():
                raise SpomError(f"{meta}: no episodes.jsonl")
            rows = read_jsonl(path)
        for r in rows:
            if not isinstance(r, dict):
                raise SpomError(f"{meta}: an episode entry is not an object ({r!r})")
            if "episode_index" not in r:
                raise SpomError(f"{meta}: an episode entry has no episode_index ({sorted(r)[:6]})")
            if _index(r["episode_index"]) is None:
                raise SpomError(f"{meta}: episode_index {r['episode_index']!r} is not an integer")
        return sorted(rows, key=lambda r: int(r["episode_index"]))

    def _success_signal(self, name: str | None) -> tuple[str, str]:
        episode_fields = set().union(*(r.keys() for r in self.episodes)) if self.episodes else set()
        where = "meta/episodes" if self.v3 else "meta/episodes.jsonl"
        if name is not None:
            if name in self.features:
                return "frame", name
            if name in episode_fields:
                return "episode", name
            raise SpomError(f"{self.root}: unknown success column '{name}': not a feature in "
                            f"meta/info.json nor an episode field in {where}")
        for col in FRAME_SUCCESS:
            if col in self.features:
                return "frame", col
        for col in EPISODE_SUCCESS:
            if col in episode_fields:
                return "episode", col
        raise SpomError(f"{self.root}: no success signal: looked for frame columns "
                        f"{', '.join(FRAME_SUCCESS)} in meta/info.json and episode fields "
                        f"{', '.join(EPISODE_SUCCESS)} in {where}; name one with --success-column")

    def describe(self) -> dict:
        return {"format": "lerobot", "path": str(self.root.resolve()), "version": self.version,
                "camera": self.camera, "success": list(self.success),
                "episodes": len(self.episodes), "frames": self.info.get("total_frames")}

    def total(self) -> int:
        return len(self.episodes)

    # --- files ----------------------------------------------------------------------------

    def _data_file(self, ep: dict) -> Path:
        idx = int(ep["episode_index"])
        chunk = idx // self.chunks_size
        try:
            if self.v3:
                rel = self.info["data_path"].format(chunk_index=int(ep["data/chunk_index"]),
                                                    file_index=int(ep["data/file_index"]))
            else:
                rel = self.info["data_path"].format(episode_chunk=chunk, episode_index=idx)
        except (KeyError, IndexError, ValueError, TypeError, AttributeError, OverflowError) as e:
            raise SpomError(f"{self.root}: episode {idx}: cannot resolve data_path ({e})") from None
        return self.root / rel

    def _video_file(self, ep: dict) -> tuple[Path, float]:
        idx = int(ep["episode_index"])
        key = self.camera
        try:
            if self.v3:
                rel = self.info["video_path"].format(
                    video_key=key, chunk_index=int(ep[f"videos/{key}/chunk_index"]),
                    file_index=int(ep[f"videos/{key}/file_index"]))
                start = float(ep[f"videos/{key}/from_timestamp"])
            else:
                chunk = idx // self.chunks_size
                rel = self.info["video_path"].format(episode_chunk=chunk, video_key=key,
                                                     episode_index=idx)
                start = 0.0
        except (KeyError, IndexError, ValueError, TypeError, AttributeError, OverflowError) as e:
            raise SpomError(f"{self.root}: episode {idx}: cannot resolve video_path ({e})") from None
        return self.root / rel, start

    def _rows(self, ep: dict, extra: list[str]) -> dict:
        """The episode's frame rows (index, time, task and `extra` columns), in frame order."""
        path = self._data_file(ep)
        idx = int(ep["episode_index"])
        if self._table_cache is None or self._table_cache[0] != path:
            self._table_cache = (path, _read_parquet(path))  # one file at a time (v3: many episodes)
        table = self._table_cache[1]
        columns = ["episode_index", "frame_index", "timestamp", *extra]
        missing = [c for c in columns if c not in table.column_names]
        if missing:
            raise SpomError(f"{path}: episode {idx}: no column {', '.join(missing)}")
        if "task_index" in table.column_names:
            columns.append("task_index")
        pa, pc = _need("pyarrow"), _need("pyarrow.compute")
        kind = table.schema.field("episode_index").type
        if not pa.types.is_integer(kind):
            raise SpomError(f"{path}: column 'episode_index' holds {kind}, not integers")
        rows = table.filter(pc.equal(table["episode_index"], idx)).select(columns).to_pydict()
        if not rows["frame_index"]:
            raise SpomError(f"{path}: episode {idx}: no frames")
        for col in ("frame_index", "task_index"):
            bad = next((v for v in rows.get(col, ()) if _index(v) is None), False)
            if bad is not False:
                raise SpomError(f"{path}: episode {idx}: {col} {bad!r} is not an integer")
        order = np.argsort(rows["frame_index"], kind="stable")
        return {k: [v[i] for i in order] for k, v in rows.items()}

    # --- Source ---------------------------------------------------------------------------

    def scan(self):
        kind, col = self.success
        for ep in self.episodes:
            idx = int(ep["episode_index"])
            rows = self._rows(ep, [col] if kind == "frame" else [])
            path = self._data_file(ep)
            path = path.relative_to(self.root) if path.is_relative_to(self.root) else path
            if kind == "frame":
                value = rows[col][-1]
                label = as_label(value, f"{self.root / path}: episode {idx}: '{col}' at the last frame")
            else:
                value = ep.get(col)
                label = as_label(value, f"{self.root}: episode {idx}: episode field '{col}'")
            text = self._task_text(ep, rows, idx)
            reward = float(np.asarray(value, dtype=np.float64).ravel()[0])
            yield SourceEpisode(idx, text, label, reward, len(rows["frame_index"]),
                                {"source_file": str(path)})

    def _task_text(self, ep: dict, rows: dict, idx: int) -> str:
        if rows.get("task_index"):
            t = int(rows["task_index"][0])
            if t not in self.tasks:
                raise SpomError(f"{self._data_file(ep)}: episode {idx}: task_index {t} is not in "
                                "the tasks table")
            return self.tasks[t]
        tasks = ep.get("tasks") or []
        tasks = [tasks] if isinstance(tasks, str) else tasks
        if not isinstance(tasks, list) or not tasks or not str(tasks[0]).strip():
            raise SpomError(f"{self.root}: episode {idx}: no task text")
        return str(tasks[0])

    def frames(self, ep: SourceEpisode, picks: list[int]) -> list:
        meta = self._by_index[ep.index]
        if not self.is_video:
            rows = self._rows(meta, [self.camera])
            return [_image_bytes(rows[self.camera][i], f"{self._data_file(meta)}: episode "
                                 f"{ep.index} frame {i}") for i in picks]
        rows = self._rows(meta, [])
        video, start = self._video_file(meta)
        if not _is_file(video):
            raise SpomError(f"{video}: video file not found (episode {ep.index}, camera {self.camera})")
        stamps = [rows["timestamp"][i] for i in picks]
        bad = next((t for t in stamps if not isinstance(t, (int, float)) or isinstance(t, bool)), False)
        if bad is not False:
            raise SpomError(f"{self._data_file(meta)}: episode {ep.index}: timestamp {bad!r} is not a number")
        times = [start + float(t) for t in stamps]
        return decode_frames(video, times, self.fps, f"{video}: episode {ep.index}")


def _image_bytes(cell, where: str) -> bytes:
    data = cell.get("bytes") if isinstance(cell, dict) else cell
    if not isinstance(data, bytes) or not data:
        raise SpomError(f"{where}: no image bytes")
    return check_encoded(data, where)


def decode_frames(path: Path, times: list[float], fps: float, where: str) -> list[np.ndarray]:
    """RGB frames shown at the given times (seconds) of a video file: for each, seek to the
    keyframe before it and decode up to it."""
    av = _need("av")
    tolerance = 0.5 / fps
    out: dict[float, np.ndarray] = {}
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            for t in sorted(set(times)):
                container.seek(max(0, int((t - tolerance) / stream.time_base)), stream=stream,
                               backward=True)
                for frame in container.decode(stream):
                    if frame.time is not None and frame.time >= t - tolerance:
                        out[t] = frame.to_ndarray(format="rgb24")
                        break
                else:
                    raise SpomError(f"{where}: the video ends before {t:.3f} s")
    except SpomError:
        raise
    except Exception as e:  # PyAV raises its own error types for unreadable files
        raise SpomError(f"{where}: cannot decode video ({type(e).__name__}: {e})") from None
    return [out[t] for t in times]
