"""LeRobotDataset v3.0 (the format of LeRobot >= 0.4.0): our episodes mapped onto it, and a streaming writer.

Layout under the dataset root (path templates and shard limits are LeRobot's):

    meta/info.json          codebase_version "v3.0", robot_type, fps, features (dtype, shape, names),
                            totals, chunks_size, data/video file size limits, data_path, video_path, splits
    meta/stats.json         per feature: min, max, mean, std, count, q01, q10, q50, q90, q99 over every frame
    meta/tasks.parquet      one row per task string (task_index; the string is the pandas index)
    meta/episodes/chunk-XXX/file-YYY.parquet
                            one row per episode: episode_index, tasks, length, data/chunk_index,
                            data/file_index, dataset_from_index, dataset_to_index, cat_studio/<attribute>,
                            stats/<feature>/<stat>, meta/episodes/chunk_index, meta/episodes/file_index
    data/chunk-XXX/file-YYY.parquet
                            one row per frame (our features, then timestamp, frame_index, episode_index,
                            index, task_index), one row group per episode
    meta/cat_studio.json    ours, which LeRobot does not read: source folder, options, skipped files

Sharding as LeRobot's writer does it: an episode never spans two files; before an episode is
written, a new file is started when the current one's size on disk plus its average bytes per row
times the episode's rows reaches `data_files_size_in_mb`; file indices run to `chunks_size - 1`,
then the chunk index steps. Episode metadata rows are buffered (10, as LeRobot) and sharded alike.

Statistics follow LeRobot's `compute_episode_stats` / `aggregate_stats` definitions (population std,
count-weighted means and quantiles when aggregating) with one difference: per-episode quantiles are
exact (`np.quantile`, linear), where LeRobot's recorder estimates them from a 5000-bin histogram.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from crp.episode import Episode
from hands.errors import CatStudioError
from hands.spec import get_hand

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000  # files per chunk folder
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200  # written to info.json as LeRobot does; we write no video
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE_PATTERN + ".parquet"
INFO_PATH, STATS_PATH, TASKS_PATH = "meta/info.json", "meta/stats.json", "meta/tasks.parquet"
PROVENANCE_PATH = "meta/cat_studio.json"
EPISODES_BUFFER = 10  # episode rows per metadata row group

# LeRobot's per-frame bookkeeping columns, appended after the dataset's own features
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILES)
POSE7_NAMES = ["x", "y", "z", "qw", "qx", "qy", "qz"]  # position (m) + quaternion (wxyz)
GOAL9_NAMES = ["x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21"]  # position + first two columns of R
CURRENT_DESCRIPTION = "raw motor current: Dynamixel present current (mA) or Unitree tau_est (Nm), per `unit`"


class LeRobotFormatError(CatStudioError):
    """Data that does not fit the LeRobot dataset being written, or a LeRobot folder that is malformed."""


@dataclass(frozen=True)
class Layout:
    """What every episode of one LeRobot dataset shares: rate, robot, per-frame features (column order)."""

    fps: int
    robot_type: str  # the hand's registry name
    dtype: str  # of every feature of ours: "float32" | "float64"
    include_sim: bool  # whether the privileged /sim datasets are features (sim.<name>)
    features: dict  # key -> {"dtype", "shape", "names", optional "unit", "description"}; ours only

    def difference(self, other: Layout) -> str | None:
        """A sentence naming the first way `other` differs from this layout, None when they agree."""
        if other.robot_type != self.robot_type:
            return f"hand {other.robot_type!r} differs from the dataset's {self.robot_type!r}"
        if other.fps != self.fps:
            return f"control rate {other.fps} Hz differs from the dataset's {self.fps} Hz"
        missing, extra = set(self.features) - set(other.features), set(other.features) - set(self.features)
        if missing or extra:
            return f"features differ from the dataset's: lacks {sorted(missing)}, has extra {sorted(extra)}"
        for key, ft in self.features.items():
            if other.features[key] != ft:
                return f"feature {key!r} is {other.features[key]}, the dataset's is {ft}"
        return None


def task_string(ep: Episode) -> str:
    """The LeRobot task of an episode: its task and object attributes, e.g. "grasp foam_cup"."""
    return " ".join(p for p in (ep.meta.task, ep.meta.object) if p) or "unspecified"


def _mapping(ep: Episode, include_sim: bool) -> list[tuple[str, np.ndarray, list | None, dict]]:
    """(key, (T, k) float64 values, names, extra metadata) for every per-frame feature of `ep`."""
    joints = list(ep.meta.joint_names)
    T = ep.n_frames
    rows = [
        ("observation.state", ep.qpos, joints, {"unit": "rad"}),
        ("observation.velocity", ep.qvel, joints, {"unit": "rad/s"}),
        (
            "observation.current",
            ep.current,
            joints,
            {"unit": ep.meta.current_unit, "description": CURRENT_DESCRIPTION},
        ),
        (
            "observation.wrist_pose",
            np.hstack([ep.wrist_pos, ep.wrist_quat]),
            POSE7_NAMES,
            {"unit": "m, wxyz"},
        ),
    ]
    if ep.goal is not None:
        rows.append(("observation.goal", ep.goal, GOAL9_NAMES, {"unit": "m, rot6d"}))
    rows += [
        (
            "action",
            ep.action,
            joints,
            {"unit": "rad", "description": "operator command q_cmd (the CRP label)"},
        ),
        ("q_ref", ep.q_ref, joints, {"unit": "rad", "description": "joint target sent to the hand"}),
        ("wrist_target", ep.wrist_target, POSE7_NAMES, {"unit": "m, wxyz"}),
    ]
    if include_sim:
        fingertips = list(get_hand(ep.meta.hand).fingertip_sites)
        for name in sorted(ep.sim):
            values = ep.sim[name].reshape(T, -1)
            known = name == "fingertip_forces" and values.shape[1] == len(fingertips)
            extra = {"unit": "N"} if known else {}
            rows.append((f"sim.{name}", values, fingertips if known else None, extra))
    return rows


def episode_layout(ep: Episode, *, dtype: str = "float32", include_sim: bool = False) -> Layout:
    """The layout `ep` would give a dataset; LeRobotFormatError when it cannot give one (rate, no frames).

    dtype: "float32" (LeRobot's usual, what its policies expect) or "float64" (bit-exact).
    """
    if dtype not in ("float32", "float64"):
        raise LeRobotFormatError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    hz = ep.meta.control_hz
    if abs(hz - round(hz)) > 1e-9:
        raise LeRobotFormatError(
            f"{ep.path}: control_hz {hz} is not a whole number (LeRobot's fps is an int)"
        )
    if ep.n_frames == 0:
        raise LeRobotFormatError(f"{ep.path}: the episode has no frames")
    features = {
        key: {"dtype": dtype, "shape": [values.shape[1]], "names": names, **extra}
        for key, values, names, extra in _mapping(ep, include_sim)
    }
    return Layout(
        fps=int(round(hz)), robot_type=ep.meta.hand, dtype=dtype, include_sim=include_sim, features=features
    )


def _column(values: np.ndarray, dtype: str) -> pa.Array:
    """(T, k) -> the Arrow column the `datasets` library gives a LeRobot feature: a scalar for k = 1,
    else a fixed-size list of k."""
    values = np.ascontiguousarray(values, dtype=dtype)
    if values.ndim == 1 or values.shape[1] == 1:
        return pa.array(values.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def _arrow_type(ft: dict) -> pa.DataType:
    item = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    return item if ft["shape"] == [1] else pa.list_(item, ft["shape"][0])


def _hf_feature(ft: dict) -> dict:
    """The `datasets` library's description of a feature's column (the parquet schema's metadata)."""
    value = {"dtype": ft["dtype"], "_type": "Value"}
    return value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0], "_type": "List"}


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics of one feature over one episode. values: (T, k) as stored (ints stay ints for min/max).

    Returns {stat: (k,)} for min, max, mean, std, q01..q99, and count (1,) = T.
    """
    x = values.reshape(len(values), -1)
    wide = x.astype(np.float64)
    stats = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": wide.mean(axis=0), "std": wide.std(axis=0)}
    stats["count"] = np.array([len(x)], dtype=np.int64)
    # np.quantile's "linear" method, from one sort for all five (np.quantile's per-call overhead
    # was the largest cost of an export)
    ordered = np.sort(wide, axis=0)
    pos = np.array(list(QUANTILES.values())) * (len(x) - 1)
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, len(x) - 1)
    frac = (pos - lo)[:, None]
    quantiles = ordered[lo] + (ordered[hi] - ordered[lo]) * frac
    stats.update(zip(QUANTILES, quantiles))
    return stats


def merge_stats(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Statistics of two disjoint sets of frames from theirs (LeRobot's `aggregate_feature_stats` for two)."""
    na, nb = a["count"].astype(np.float64), b["count"].astype(np.float64)
    n = na + nb
    mean = (a["mean"] * na + b["mean"] * nb) / n
    var = (
        (a["std"] ** 2 + (a["mean"] - mean) ** 2) * na + (b["std"] ** 2 + (b["mean"] - mean) ** 2) * nb
    ) / n
    out = {
        "min": np.minimum(a["min"], b["min"]),
        "max": np.maximum(a["max"], b["max"]),
        "mean": mean,
        "std": np.sqrt(var),
        "count": a["count"] + b["count"],
    }
    for key in QUANTILES:
        out[key] = (a[key] * na + b[key] * nb) / n
    return out


class _Shards:
    """Parquet files `<template>` under `root`, one row group per `write`, rotated by LeRobot's size rule."""

    def __init__(self, root: Path, template: str, chunks_size: int, limit_mb: float):
        self.root, self.template, self.chunks_size, self.limit_mb = root, template, chunks_size, limit_mb
        self.chunk, self.file = 0, 0
        self.rows_in_file = 0
        self.files: list[Path] = []
        self._writer: pq.ParquetWriter | None = None

    def _path(self) -> Path:
        return self.root / self.template.format(chunk_index=self.chunk, file_index=self.file)

    def place(self, rows: int) -> tuple[int, int]:
        """(chunk, file) the next `rows` rows go to; starts a new file if they would overflow this one."""
        if self._writer is not None and self.rows_in_file:
            size_mb = self._path().stat().st_size / 2**20
            if size_mb + size_mb / self.rows_in_file * rows >= self.limit_mb:
                self.close()
                if self.file == self.chunks_size - 1:
                    self.chunk, self.file = self.chunk + 1, 0
                else:
                    self.file += 1
        return self.chunk, self.file

    def write(self, table: pa.Table) -> None:
        if self._writer is None:
            path = self._path()
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(path, table.schema, compression="snappy", use_dictionary=True)
            self.files.append(path)
            self.rows_in_file = 0
        self._writer.write_table(table)
        self.rows_in_file += table.num_rows

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False) + "\n")


def _tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as pandas writes a DataFrame({"task_index": ...}, index=tasks), which is how
    LeRobot stores it and reads it back (`pd.read_parquet(...)`, the task string as the index)."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": None,
                "field_name": "__index_level_0__",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
    }
    schema = pa.schema(
        [("task_index", pa.int64()), ("__index_level_0__", pa.string())],
        metadata={"pandas": json.dumps(pandas_meta)},
    )
    return pa.table([pa.array(range(len(tasks)), pa.int64()), pa.array(tasks, pa.string())], schema=schema)


# Per-episode attributes of ours, kept as episode metadata columns (LeRobot reads and ignores them).
EPISODE_EXTRAS = {
    "cat_studio/source": pa.string(),  # episode file, relative to the exported folder
    "cat_studio/hand": pa.string(),
    "cat_studio/task": pa.string(),
    "cat_studio/object": pa.string(),
    "cat_studio/operator": pa.string(),
    "cat_studio/assist_mode": pa.string(),
    "cat_studio/checkpoint": pa.string(),
    "cat_studio/assist_segments": pa.string(),  # JSON [[from_frame, to_frame, mode, checkpoint], ...]
    "cat_studio/tags": pa.string(),  # JSON list of the operator's tags
    "cat_studio/note": pa.string(),  # the operator's note
    "cat_studio/seed": pa.int64(),
    "cat_studio/success": pa.bool_(),  # null when the metrics carry no success flag
    "cat_studio/metrics": pa.string(),  # JSON object
    "cat_studio/created": pa.string(),
    "cat_studio/software_version": pa.string(),
    "cat_studio/recovered": pa.bool_(),
}


def episode_extras(ep: Episode, source: str) -> dict:
    m = ep.meta
    return {
        "cat_studio/source": source,
        "cat_studio/hand": m.hand,
        "cat_studio/task": m.task,
        "cat_studio/object": m.object,
        "cat_studio/operator": m.operator,
        "cat_studio/assist_mode": m.assist_mode,
        "cat_studio/checkpoint": m.checkpoint,
        "cat_studio/assist_segments": json.dumps(
            [[g.start, g.stop, g.mode, g.checkpoint] for g in ep.assist_segments()]
        ),
        "cat_studio/tags": json.dumps(list(m.tags)),
        "cat_studio/note": m.note,
        "cat_studio/seed": int(m.seed),
        "cat_studio/success": m.success,
        "cat_studio/metrics": json.dumps(m.metrics, sort_keys=True),
        "cat_studio/created": m.created,
        "cat_studio/software_version": m.software_version,
        "cat_studio/recovered": bool(m.recovered),
    }


class LeRobotWriter:
    """Writes a LeRobotDataset v3.0 under `root` one episode at a time; holds one episode, never the dataset.

    `add(ep, source)` appends an episode that has the writer's `layout` (see `episode_layout`);
    `finish(provenance)` writes the metadata files and returns info.json's content. Not thread-safe.
    """

    def __init__(
        self,
        root: Path,
        layout: Layout,
        *,
        chunks_size: int = DEFAULT_CHUNK_SIZE,
        data_files_size_in_mb: int = DEFAULT_DATA_FILE_SIZE_IN_MB,
    ):
        if chunks_size < 1 or data_files_size_in_mb <= 0:
            raise LeRobotFormatError(
                f"chunks_size must be >= 1 and data_files_size_in_mb > 0, "
                f"got {chunks_size} and {data_files_size_in_mb}"
            )
        self.root, self.layout = Path(root), layout
        self.chunks_size, self.data_files_size_in_mb = chunks_size, data_files_size_in_mb
        self.features = {**layout.features, **DEFAULT_FEATURES}
        self._data = _Shards(self.root, DATA_PATH, chunks_size, data_files_size_in_mb)
        self._episodes = _Shards(self.root, EPISODES_PATH, chunks_size, data_files_size_in_mb)
        hf_meta = {"info": {"features": {k: _hf_feature(ft) for k, ft in self.features.items()}}}
        self._data_schema = pa.schema(
            [(k, _arrow_type(ft)) for k, ft in self.features.items()],
            metadata={"huggingface": json.dumps(hf_meta)},
        )
        self._episodes_schema = self._make_episodes_schema()
        self._buffer: list[dict] = []
        self.tasks: dict[str, int] = {}
        self.stats: dict[str, dict] | None = None
        self.total_episodes = self.total_frames = 0

    def _make_episodes_schema(self) -> pa.Schema:
        fields = [
            ("episode_index", pa.int64()),
            ("tasks", pa.list_(pa.string())),
            ("length", pa.int64()),
            ("data/chunk_index", pa.int64()),
            ("data/file_index", pa.int64()),
            ("dataset_from_index", pa.int64()),
            ("dataset_to_index", pa.int64()),
            *EPISODE_EXTRAS.items(),
        ]
        for key, ft in self.features.items():
            is_int = ft["dtype"].startswith("int")
            for stat in STAT_KEYS:
                item = pa.int64() if stat == "count" or (is_int and stat in ("min", "max")) else pa.float64()
                fields.append((f"stats/{key}/{stat}", pa.list_(item)))
        fields += [("meta/episodes/chunk_index", pa.int64()), ("meta/episodes/file_index", pa.int64())]
        return pa.schema(fields)

    def add(self, ep: Episode, source: str) -> int:
        """Append `ep` (which must have this writer's layout); returns its episode_index."""
        layout = episode_layout(ep, dtype=self.layout.dtype, include_sim=self.layout.include_sim)
        problem = self.layout.difference(layout)
        if problem:
            raise LeRobotFormatError(f"{ep.path}: {problem}")
        T, index = ep.n_frames, self.total_episodes
        task = task_string(ep)
        task_index = self.tasks.setdefault(task, len(self.tasks))
        stored = {key: v.astype(self.layout.dtype) for key, v, _, _ in _mapping(ep, self.layout.include_sim)}
        stored["timestamp"] = (ep.time - ep.time[0]).astype(np.float32)  # s since the episode's first frame
        stored["frame_index"] = np.arange(T, dtype=np.int64)
        stored["episode_index"] = np.full(T, index, dtype=np.int64)
        stored["index"] = np.arange(self.total_frames, self.total_frames + T, dtype=np.int64)
        stored["task_index"] = np.full(T, task_index, dtype=np.int64)

        chunk, file = self._data.place(T)
        columns = [_column(stored[k], ft["dtype"]) for k, ft in self.features.items()]
        self._data.write(pa.Table.from_arrays(columns, schema=self._data_schema))

        ep_stats = {key: feature_stats(stored[key]) for key in self.features}
        self.stats = (
            ep_stats
            if self.stats is None
            else {k: merge_stats(self.stats[k], ep_stats[k]) for k in self.features}
        )
        row = {
            "episode_index": index,
            "tasks": [task],
            "length": T,
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": self.total_frames,
            "dataset_to_index": self.total_frames + T,
            **episode_extras(ep, source),
        }
        for key, st in ep_stats.items():
            row.update({f"stats/{key}/{stat}": st[stat].tolist() for stat in STAT_KEYS})
        self._buffer.append(row)
        if len(self._buffer) >= EPISODES_BUFFER:
            self._flush_episodes()
        self.total_episodes += 1
        self.total_frames += T
        return index

    def _flush_episodes(self) -> None:
        if not self._buffer:
            return
        chunk, file = self._episodes.place(len(self._buffer))
        for row in self._buffer:
            row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = chunk, file
        self._episodes.write(pa.Table.from_pylist(self._buffer, schema=self._episodes_schema))
        self._buffer.clear()

    def info(self) -> dict:
        """meta/info.json's content, keys in LeRobot's order."""
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.layout.robot_type,
            "total_episodes": self.total_episodes,
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_files_size_in_mb,
            "video_files_size_in_mb": DEFAULT_VIDEO_FILE_SIZE_IN_MB,
            "fps": self.layout.fps,
            "splits": {"train": f"0:{self.total_episodes}"},
            "data_path": DATA_PATH,
            "video_path": None,
            "features": self.features,
        }

    def finish(self, provenance: dict) -> dict:
        """Close the shards and write info, stats, tasks and our provenance. Returns info.json's content."""
        if not self.total_episodes:
            raise LeRobotFormatError(f"{self.root}: no episode was added; a LeRobot dataset needs one")
        self._flush_episodes()
        self._data.close()
        self._episodes.close()
        info = self.info()
        _write_json(self.root / INFO_PATH, info)
        _write_json(
            self.root / STATS_PATH,
            {k: {s: v.tolist() for s, v in st.items()} for k, st in self.stats.items()},
        )
        pq.write_table(_tasks_table(list(self.tasks)), self.root / TASKS_PATH)
        _write_json(
            self.root / PROVENANCE_PATH,
            {**provenance, "data_files": [str(p.relative_to(self.root)) for p in self._data.files]},
        )
        return info

    def abort(self) -> None:
        """Close open files without writing metadata (the caller removes the folder)."""
        self._data.close()
        self._episodes.close()


def is_lerobot_dataset(path: Path) -> bool:
    return (Path(path) / INFO_PATH).is_file()


__all__ = [
    "CODEBASE_VERSION",
    "Layout",
    "LeRobotFormatError",
    "LeRobotWriter",
    "episode_layout",
    "feature_stats",
    "is_lerobot_dataset",
    "merge_stats",
    "task_string",
]
