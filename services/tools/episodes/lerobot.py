"""Episodes -> a LeRobotDataset (format v3.0, what ``lerobot`` 0.4 reads), written with pyarrow and PyAV.

Streams are put on the export grid exactly as the zarr export does (``export.align``: joint states,
actions and tactile interpolated, camera frames sample-and-hold, a hole longer than ``max_gap_s``
leaves the episode out and says where). The grid's step ``k`` is the frame ``k`` at
``timestamp = k / fps`` of its episode.

Layout (``root/``)::

    meta/info.json                          codebase_version v3.0, fps, features, paths, totals
    meta/stats.json                         min/max/mean/std/count/q01..q99 per feature (images: per channel, in [0, 1])
    meta/tasks.parquet                      the task strings (the index) and their task_index
    meta/episodes/chunk-000/file-000.parquet one row per episode: length, tasks, where its frames and
                                            video segments are, its stats, and the source file and success
    data/chunk-000/file-000.parquet         one row per frame
    videos/<image key>/chunk-000/file-000.mp4   every episode's frames in a row, per camera

Features, declared from the robot: ``observation.state`` (each recorded side: measured arm q, hand q,
named ``{side}/<joint>``), ``action`` (what robot-driver applied: arm q, hand q_active), ``observation.tactile``
(touch sensor counts, named ``{side}/<sensor>``), ``observation.environment_state`` (the sim's objects, when
the scene was recorded: ``<object>/x, y, z, qw, qx, qy, qz``), ``observation.images.<camera>`` (video), and LeRobot's
``timestamp``, ``frame_index``, ``episode_index``, ``index``, ``task_index``.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from fractions import Fraction
from pathlib import Path
from typing import Any, cast

import numpy as np

from bunny import features as F
from bunny.features import image_key
from bunny.messages import Side
from bunny.robots.robotfile import Robot
from bunny_services.tools.episodes.episode_file import EpisodeFile
from bunny_services.tools.episodes.export import MAX_GAP_S, Aligned, ExportError, ExportReport, aligned_episodes
from bunny_services.tools.episodes.ways import Turn, Ways

CODEBASE_VERSION = "v3.0"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
#: LeRobot's own encoding (AV1, 4:2:0, a key frame every 2 frames: cheap random access for training)
VIDEO_CODEC, VIDEO_PIX_FMT, VIDEO_OPTIONS = "libsvtav1", "yuv420p", {"g": "2", "crf": "30", "preset": "12"}
DEFAULT_TASK = "teleoperation"
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-feature statistics over frames (axis 0)."""
    x = x.reshape(len(x), -1).astype(np.float64)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0)
    return out


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of (N, H, W, 3) uint8 frames in [0, 1], shaped (3, 1, 1) as LeRobot keeps them."""
    step = max(1, len(frames) // 100)  # ~100 frames, as LeRobot samples them
    px = frames[::step].reshape(-1, 3).astype(np.float64) / 255.0
    per = stats(px)
    per["count"] = np.array([len(frames[::step])])
    return {k: v if k == "count" else v.reshape(3, 1, 1) for k, v in per.items()}


def _jsonable(d: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {f: {k: np.asarray(v).tolist() for k, v in s.items()} for f, s in d.items()}


class _Video:
    """One camera's mp4: every episode's frames in a row, pts = the dataset frame count at the fps."""

    def __init__(self, path: Path, fps: int, width: int, height: int, codec: str) -> None:
        import av

        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its settings at every start otherwise
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w")
        options = VIDEO_OPTIONS if codec == "libsvtav1" else {"g": VIDEO_OPTIONS["g"]}
        self.stream = cast("av.VideoStream", self.container.add_stream(codec, rate=fps, options=options))
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, VIDEO_PIX_FMT
        self.stream.time_base = Fraction(1, fps)
        self.frames = 0

    def add(self, frames: np.ndarray) -> None:
        import av

        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.frames
            self.frames += 1
            self.container.mux(self.stream.encode(frame))

    def close(self) -> None:
        self.container.mux(self.stream.encode(None))
        self.container.close()


@dataclass
class _Writer:
    root: Path
    fps: int
    codec: str
    features: dict[str, dict[str, Any]] = field(default_factory=dict)
    tasks: dict[str, int] = field(default_factory=dict)
    frames: list[dict[str, np.ndarray]] = field(default_factory=list)
    episodes: list[dict[str, Any]] = field(default_factory=list)
    videos: dict[str, _Video] = field(default_factory=dict)
    video_frames: dict[str, list[np.ndarray]] = field(default_factory=dict)  # a sample per episode, for stats
    total: int = 0

    def declare(self, a: Aligned, robot: Robot) -> None:
        self.features = {F.STATE: {"dtype": "float32", "shape": [a.state.shape[1]],
                                               "names": a.state_names},
                         F.ACTION: {"dtype": "float32", "shape": [a.action.shape[1]], "names": a.action_names}}
        if a.environment is not None:
            self.features[F.ENVIRONMENT] = {
                "dtype": "float32", "shape": [a.environment.shape[1]], "names": a.environment_names}
        if a.tactile_force is not None:
            self.features[F.TACTILE] = {"dtype": "float32", "shape": [a.tactile_force.shape[1]],
                                                    "names": a.tactile_sites}
        for cam, frames in a.images.items():
            h, w = frames.shape[1:3]
            if h % 2 or w % 2:
                raise ExportError(f"camera {cam!r} is {w}x{h}: the video needs even sizes (pass --image-size)")
            self.features[image_key(cam)] = {
                "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                "info": {"video.height": h, "video.width": w, "video.codec": _codec_name(self.codec),
                         "video.pix_fmt": VIDEO_PIX_FMT, "video.is_depth_map": False, "video.fps": self.fps,
                         "video.channels": 3, "has_audio": False}}
            self.videos[cam] = _Video(self.root / VIDEO_PATH.format(video_key=image_key(cam), chunk_index=0,
                                                                    file_index=0), self.fps, w, h, self.codec)
        self.features.update(INDEX_FEATURES)
        self.robot_type = robot.name

    def check_same(self, ep: EpisodeFile, a: Aligned) -> None:
        state, action = self.features[F.STATE], self.features[F.ACTION]
        tactile = self.features.get(F.TACTILE, {}).get("names")
        environment = self.features.get(F.ENVIRONMENT, {}).get("names")
        cams = {k.removeprefix(F.IMAGE_PREFIX) for k, f in self.features.items() if f["dtype"] == "video"}
        if (a.state_names != state["names"] or a.action_names != action["names"] or set(a.images) != cams
                or (a.tactile_sites if a.tactile_force is not None else None) != tactile
                or (a.environment_names if a.environment is not None else None) != environment):
            raise ExportError(f"{ep.path.name}: its features (joints, cameras, touch sensors or the scene's "
                              "objects) differ from the first episode's")
        for cam, frames in a.images.items():
            shape = self.features[image_key(cam)]["shape"]
            if list(frames.shape[1:]) != shape:
                raise ExportError(f"{ep.path.name}: camera {cam!r} is {frames.shape[2]}x{frames.shape[1]}, the "
                                  f"first episode's {shape[1]}x{shape[0]} (pass --image-size)")

    def add(self, ep: EpisodeFile, a: Aligned) -> None:
        n, index = len(a.stamp_ns), len(self.episodes)
        task = ep.task or DEFAULT_TASK
        task_index = self.tasks.setdefault(task, len(self.tasks))
        columns = {F.STATE: a.state, F.ACTION: a.action,
                   "timestamp": (np.arange(n) / self.fps).astype(np.float32),
                   "frame_index": np.arange(n, dtype=np.int64),
                   "episode_index": np.full(n, index, np.int64),
                   "index": np.arange(self.total, self.total + n, dtype=np.int64),
                   "task_index": np.full(n, task_index, np.int64)}
        if a.tactile_force is not None:
            columns[F.TACTILE] = a.tactile_force
        if a.environment is not None:
            columns[F.ENVIRONMENT] = a.environment
        row: dict[str, Any] = {
            "episode_index": index, "tasks": [task], "length": n,
            "data/chunk_index": 0, "data/file_index": 0,
            "dataset_from_index": self.total, "dataset_to_index": self.total + n,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            "source_file": ep.path.name, "success": ep.success, "start_stamp_ns": int(a.stamp_ns[0])}
        ep_stats = {k: stats(v) for k, v in columns.items()}
        for cam, frames in a.images.items():
            key = image_key(cam)
            video = self.videos[cam]
            row |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                    f"videos/{key}/from_timestamp": video.frames / self.fps,
                    f"videos/{key}/to_timestamp": (video.frames + n) / self.fps}
            video.add(frames)
            ep_stats[key] = image_stats(frames)
            self.video_frames.setdefault(cam, []).append(frames[:: max(1, n // 20)])
        for feature, s in ep_stats.items():
            row |= {f"stats/{feature}/{k}": np.asarray(v).tolist() for k, v in s.items()}
        self.frames.append(columns)
        self.episodes.append(row)
        self.total += n

    def finish(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        for video in self.videos.values():
            video.close()
        data: dict[str, Any] = {}
        for name, ft in self.features.items():
            if ft["dtype"] == "video":
                continue
            values = np.concatenate([f[name] for f in self.frames])
            if ft["shape"] == [1]:
                data[name] = pa.array(values)
            else:  # a fixed-size list per frame: datasets' Sequence(length=D)
                width = ft["shape"][0]
                data[name] = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), pa.float32()), width)
        path = self.root / DATA_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(data), path, compression="snappy")
        (self.root / EPISODES_PATH).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), self.root / EPISODES_PATH)
        _write_tasks(self.root / "meta/tasks.parquet", self.tasks)
        all_stats = {name: stats(np.concatenate([f[name] for f in self.frames])) for name in self.frames[0]}
        all_stats |= {image_key(cam): image_stats(np.concatenate(parts)) for cam, parts in self.video_frames.items()}
        (self.root / "meta/stats.json").write_text(json.dumps(_jsonable(all_stats), indent=2))
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": self.robot_type,
                "total_episodes": len(self.episodes), "total_frames": self.total, "total_tasks": len(self.tasks),
                "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": self.fps,
                "splits": {"train": f"0:{len(self.episodes)}"}, "data_path": DATA_PATH,
                "video_path": VIDEO_PATH if self.videos else None, "features": self.features}
        (self.root / "meta/info.json").write_text(json.dumps(info, indent=4))


def _codec_name(codec: str) -> str:
    import av

    return str(av.codec.Codec(codec, "w").canonical_name)


def _write_tasks(path: Path, tasks: dict[str, int]) -> None:
    """``tasks.parquet`` as pandas writes a frame indexed by the task string (LeRobot reads it with pandas)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    names = list(tasks)
    pandas_meta = {"index_columns": ["__index_level_0__"], "column_indexes": [], "pandas_version": "2.2.0",
                   "creator": {"library": "pyarrow", "version": pa.__version__},
                   "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                "numpy_type": "int64", "metadata": None},
                               {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": None}]}
    table = pa.table({"task_index": pa.array([tasks[n] for n in names], pa.int64()),
                      "__index_level_0__": pa.array(names, pa.string())})
    pq.write_table(table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()}), path)


def tactile_in_state(a: Aligned) -> Aligned:
    """The touch sensors appended to ``observation.state`` (names ``{side}/<sensor>``), for the
    policies that read only the state and images (ACT, Diffusion Policy): the way to train one with
    touch. ``observation.tactile`` stays as it is."""
    if a.tactile_force is None:
        raise ExportError("--tactile-in-state: the episode has no touch sensors (or --no-tactile)")
    return replace(a, state=np.concatenate([a.state, a.tactile_force], axis=1),
                   state_names=[*a.state_names, *a.tactile_sites])


def export_lerobot(paths: list[Path], output: Path, *, fps: int = 10, images: bool = True,
                   image_size: tuple[int, int] | None = None, tactile: bool = True, overwrite: bool = False,
                   only_success: bool = False, robot: Robot | None = None, max_gap_s: float = MAX_GAP_S,
                   codec: str = VIDEO_CODEC, state_with_tactile: bool = False,
                   object_fields: Sequence[str] | None = None, turns: Sequence[Turn] = (),
                   sides: Sequence[Side] | None = None, objects: Sequence[str] | None = None) -> ExportReport:
    """Write ``paths`` as one LeRobotDataset at ``output`` (its ``root``); one episode at a time in memory.
    ``state_with_tactile``: :func:`tactile_in_state`; ``object_fields``: of bunny.features.FIELDS, what
    each sim object holds in ``observation.environment_state`` (default its pose: x, y, z, qw, qx, qy,
    qz; ``x,y,z``: positions only, for objects whose turn about the vertical does not matter to the
    task, as the round toy's; ``right_ee_dx,right_ee_dy,right_ee_dz``: where it is from the right hand);
    ``sides``: the arms and hands exported (None: every one recorded; a task done with one hand, so
    that the other's idle jitter is neither input nor target); ``objects``: the sim's objects that
    ``observation.environment_state`` holds (None: all)."""
    from bunny_services.tools.episodes.export import recorded_robot

    if int(fps) != fps or fps <= 0:
        raise ExportError(f"fps must be a positive whole number (LeRobot's), not {fps}")
    output = Path(output)
    if output.exists():
        if not overwrite:
            raise FileExistsError(f"{output} exists (use --overwrite)")
        shutil.rmtree(output)
    writer = _Writer(output, int(fps), codec)
    skipped: list[dict[str, str]] = []
    ways = Ways()
    first: EpisodeFile | None = None
    try:
        for ep, a in aligned_episodes(paths, skipped, only_success=only_success, turns=turns, ways=ways,
                                      rate_hz=float(fps), images=images, image_size=image_size, tactile=tactile,
                                      robot=robot, max_gap_s=max_gap_s, sides=sides, objects=objects,
                                      object_fields=F.POSE_FIELDS if object_fields is None else tuple(object_fields)):
            if state_with_tactile:
                a = tactile_in_state(a)
            if first is None:
                first = ep
                writer.declare(a, robot if robot is not None else recorded_robot(ep))
            writer.check_same(ep, a)
            writer.add(ep, a)
        if first is None:
            raise ExportError("no episode to export" + "".join(f"; {s['reason']}" for s in skipped))
        writer.finish()
    except BaseException:
        for video in writer.videos.values():
            video.container.close()
        shutil.rmtree(output, ignore_errors=True)
        raise
    episodes = [{"file": e["source_file"], "task": e["tasks"][0], "success": e["success"], "steps": e["length"]}
                for e in writer.episodes]
    return ExportReport(str(output), episodes, writer.total, skipped, ways.warnings())
