"""The episode file: one HDF5 file per demonstration, the project's one data format.

This module is the schema of record: `CHANNELS` (every dataset: key, per-frame shape, unit,
presence; all float64), the `/sim` names (`SIM_FINGERTIP_FORCES`, `sim_observation_entries`) and
`ATTRIBUTES` (the root attributes). The writer side builds on it: `Frame` is one recorded tick,
`make_frame` the one constructor a recording caller uses (the studio and `eval.rollout`), `columns`
stacks frames into datasets, `EpisodeWriter` writes them; the reader side, `read_episode`,
validates a file against the same tables, the one validation of an episode file (inspect, training
and the studio's Retrain use it, many files at once through `crp.episode_scan`), reading it through
`crp.episode_checks` so a malformed or hostile file is only ever an `EpisodeError`.
recordings/README.md restates them and tests/test_episode.py checks that it does.

Layout: T frames at the control rate, n hand joints in `joint_names` order, ACT's naming where it
fits (`/observations/qpos`, `/action`, ...), every dataset float64 and sharing T; `/sim/<name>`
holds privileged sim-only data (`fingertip_forces` (T, n_fingers) N, `obs_<key>` for the scene's
numeric observations), never a policy input.

Frame t pairs the measurement tick t acted on (the state its assist mode saw) with the commands
issued at tick t.

Presence: a required dataset is always there. An `absent_ok` one holds what only some hands have
(a measured wrist and a wrist target: the sim hand hangs on a mocap wrist, a real LEAP or Dex3
hand alone has none); where it was not measured it is not written, and the root attribute
`absent_channels` lists it. Nothing is ever filled in for it. An optional one (the goal) exists
only for tasks that have it.

The assist mode per frame: `/assist` (T,) holds each frame's row of the root attribute
`assist_table` ([mode, checkpoint] pairs in order of first use), so a mode or checkpoint switched
mid-take is kept (`Episode.assist_segments`); the attribute is rewritten before the flush of the
batch that brings a new pair. The root attributes `tags` and `note` hold the operator's words.
All three came after schema 2 was set and are optional: a file without them reads as one run of
its `assist_mode` and `checkpoint`, no tags and no note.

Older files, all still read: schema 1 had no `absent_channels` (every channel but the goal was
written; a real hand's studio take of schema 1 holds zeros and an identity quaternion for the
wrist, which cannot be told from data: such takes have task ""), its studio takes named the
privileged forces `sim/fingertip_force` (read as `fingertip_forces`) and its collected episodes
wrote assist mode "retarget" (read as "Retargeting"). Schema 1 studio takes also paired the
commands of tick t with the state measured after them (one tick later than this layout).

Files are written uncompressed and chunked along time so an append never moves existing data:
after a flush the file on disk is a complete, readable episode, which is what makes the recorder
crash-safe.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np

from crp import episode_checks as checks
from crp.errors import EpisodeError, HandMismatchError, MissingKeyError, SchemaVersionError
from hands.base import HandState
from hands.errors import UnknownHandError
from hands.spec import HandSpec, get_hand

SCHEMA_VERSION = 2
SOFTWARE_VERSION = "0.1.0"
CHUNK_ROWS = 256  # frames per HDF5 chunk (~8.5 s at 30 Hz)
DTYPE = np.float64  # of every dataset

REQUIRED, ABSENT_OK, OPTIONAL = "required", "absent_ok", "optional"

# Assistance modes as files spell them: the studio's display names (teleop.assist uses these).
RETARGETING = "Retargeting"
CRP_NO_CURRENT = "CRP w/o current"
CRP_CURRENT = "CRP w/ current"
CURRENT_GUARD = "Current guard"  # a current-threshold controller, no learning (teleop.current_guard)
ASSIST_MODES: tuple[str, ...] = (RETARGETING, CRP_NO_CURRENT, CRP_CURRENT, CURRENT_GUARD)
LEGACY_ASSIST_MODES = {"retarget": RETARGETING}  # schema 1 collected episodes

# The assist mode per frame: dataset `/assist` holds, per frame, the row of the root attribute
# `assist_table` (JSON list of [mode, checkpoint] pairs in order of first use) that ran. A batch
# hands it to the writer as (mode, checkpoint) pairs (`Frame.assist`); the writer numbers them.
ASSIST_KEY = "assist"
MAX_TAGS, MAX_TAG_CHARS, MAX_NOTE_CHARS = 32, 64, 4000


@dataclass(frozen=True)
class Channel:
    """One dataset of an episode file.

    key: HDF5 path (its last part names the `Episode` attribute it is read into); frame_field:
    the `Frame` attribute it is written from; shape: per-frame shape, "n" standing for the hand's
    joints; unit; presence: REQUIRED, ABSENT_OK or OPTIONAL (module docstring). dtype: DTYPE.
    """

    key: str
    frame_field: str
    shape: tuple
    unit: str
    presence: str

    @property
    def field(self) -> str:
        return self.key.rsplit("/", 1)[-1]

    def frame_shape(self, n: int) -> tuple[int, ...]:
        """The per-frame shape for a hand of n joints."""
        return tuple(n if d == "n" else d for d in self.shape)


# fmt: off
CHANNELS: tuple[Channel, ...] = (
    #       key                        Frame field     shape   unit            presence
    Channel("time",                    "t",            (),     "s",            REQUIRED),
    Channel("observations/qpos",       "q",            ("n",), "rad",          REQUIRED),
    Channel("observations/qvel",       "dq",           ("n",), "rad/s",        REQUIRED),
    Channel("observations/current",    "current",      ("n",), "current_unit", REQUIRED),
    Channel("observations/wrist_pos",  "wrist_pos",    (3,),   "m",            ABSENT_OK),
    Channel("observations/wrist_quat", "wrist_quat",   (4,),   "wxyz",         ABSENT_OK),
    Channel("observations/goal",       "goal",         (9,),   "m, -",         OPTIONAL),
    Channel("action",                  "q_cmd",        ("n",), "rad",          REQUIRED),
    Channel("q_ref",                   "q_ref",        ("n",), "rad",          REQUIRED),
    Channel("wrist_target",            "wrist_target", (7,),   "m, wxyz",      ABSENT_OK),
    Channel("intent",                  "intent",       ("n",), "rad",          OPTIONAL),
    Channel("assist",                  "assist",       (),     "index",        OPTIONAL),
)
# fmt: on
CHANNEL = {c.key: c for c in CHANNELS}
WRIST_CHANNELS: tuple[str, ...] = tuple(c.key for c in CHANNELS if c.presence == ABSENT_OK)

SIM_GROUP = "sim"
SIM_FINGERTIP_FORCES = "fingertip_forces"  # (n_fingers,) N, normal contact force per fingertip
SIM_OBS_PREFIX = "obs_"  # obs_<key>: a numeric entry of the scene's observation()
SIM_OBS_MAX_VALUES = 64  # larger observation entries are not stored
SIM_MJ_QPOS = "mj_qpos"  # (nq,) the whole MuJoCo qpos (hand, objects, pads): what replay draws
SIM_MJ_MOCAP = "mj_mocap"  # (nmocap, 7) mocap body poses, position (m) + quaternion (wxyz)
SIM_ALIASES = {"fingertip_force": SIM_FINGERTIP_FORCES}  # schema 1 studio takes

# Root attributes: name -> type as stored (lists and dicts are JSON strings).
# fmt: off
ATTRIBUTES: dict[str, str] = {
    "schema_version": "int", "hand": "str", "joint_names": "str", "current_unit": "str",
    "control_hz": "float", "task": "str", "object": "str", "operator": "str", "assist_mode": "str",
    "checkpoint": "str", "seed": "int", "metrics": "str", "software_version": "str", "created": "str",
    "recovered": "bool", "absent_channels": "str", "assist_table": "str", "tags": "str", "note": "str",
}
# fmt: on
_STR_ATTRS = ("hand", "current_unit", "task", "object", "operator", "assist_mode", "checkpoint")


def parse_tags(text: str) -> tuple[str, ...]:
    """Operator tags from a comma-separated text ("slip, retry" -> ("slip", "retry")): stripped,
    empty ones dropped, repeats kept once; EpisodeError if a tag is too long or there are too many."""
    tags: list[str] = []
    for part in str(text).split(","):
        tag = " ".join(part.split())
        if tag and tag not in tags:
            tags.append(tag)
    return check_tags(tags, "tags")


def check_tags(tags: Sequence[str], where: str) -> tuple[str, ...]:
    tags = tuple(tags)
    if len(tags) > MAX_TAGS:
        raise EpisodeError(f"{where}: {len(tags)} tags, expected at most {MAX_TAGS}")
    for tag in tags:
        if not isinstance(tag, str) or not tag.strip() or "," in tag or len(tag) > MAX_TAG_CHARS:
            raise EpisodeError(
                f"{where}: tag {tag!r} must be a non-empty text of at most {MAX_TAG_CHARS} characters "
                "without commas"
            )
    if len(set(tags)) != len(tags):
        raise EpisodeError(f"{where}: tags {list(tags)} repeat a tag")
    return tags


def check_note(note: str, where: str) -> str:
    if not isinstance(note, str) or len(note) > MAX_NOTE_CHARS:
        raise EpisodeError(f"{where}: the note must be a text of at most {MAX_NOTE_CHARS} characters")
    return note


def check_assist(pair, where: str) -> tuple[str, str]:
    """A (mode, checkpoint) pair: mode one of ASSIST_MODES, checkpoint a text ("" for none)."""
    if not (isinstance(pair, (tuple, list)) and len(pair) == 2 and all(isinstance(x, str) for x in pair)):
        raise EpisodeError(f"{where}: assist {pair!r} must be a (mode, checkpoint) pair of texts")
    mode = LEGACY_ASSIST_MODES.get(pair[0], pair[0])
    if mode not in ASSIST_MODES:
        raise EpisodeError(f"{where}: assist mode {pair[0]!r} is not one of {list(ASSIST_MODES)}")
    return (mode, pair[1])


def _check_absent(absent: Sequence[str], where: str) -> tuple[str, ...]:
    absent = tuple(absent)
    bad = [k for k in absent if k not in WRIST_CHANNELS]
    if bad or len(set(absent)) != len(absent):
        raise EpisodeError(
            f"{where}: 'absent_channels' {list(absent)} must name distinct channels among "
            f"{list(WRIST_CHANNELS)} (the others are always written)"
        )
    return absent


@dataclass(frozen=True)
class EpisodeMeta:
    """What an episode is: the root attributes of its file (`ATTRIBUTES`)."""

    hand: str
    joint_names: tuple[str, ...]
    current_unit: str
    control_hz: float
    task: str = ""
    object: str = ""
    operator: str = ""
    seed: int = 0
    assist_mode: str = RETARGETING
    checkpoint: str = ""
    metrics: dict = field(default_factory=dict, compare=False)
    software_version: str = SOFTWARE_VERSION
    created: str = ""
    schema_version: int = SCHEMA_VERSION
    recovered: bool = False
    absent_channels: tuple[str, ...] = ()  # datasets of WRIST_CHANNELS that were not measured
    assist_table: tuple[tuple[str, str], ...] = ()  # (mode, checkpoint) rows `/assist` points into
    tags: tuple[str, ...] = ()  # the operator's tags
    note: str = ""  # the operator's free-text note

    def __post_init__(self) -> None:
        object.__setattr__(self, "absent_channels", _check_absent(self.absent_channels, "EpisodeMeta"))
        table = tuple(check_assist(p, "EpisodeMeta assist_table") for p in self.assist_table)
        if len(set(table)) != len(table):
            raise EpisodeError(f"EpisodeMeta: assist_table {[list(p) for p in table]} repeats a row")
        object.__setattr__(self, "assist_table", table)
        object.__setattr__(self, "tags", check_tags(self.tags, "EpisodeMeta"))
        check_note(self.note, "EpisodeMeta")

    @classmethod
    def for_hand(cls, spec: HandSpec, **kwargs) -> EpisodeMeta:
        """Meta with the hand fields taken from `spec`; other fields from kwargs."""
        return cls(
            hand=spec.name,
            joint_names=tuple(spec.joint_names),
            current_unit=spec.current_unit,
            control_hz=float(spec.control_hz),
            **kwargs,
        )

    def stamped(self) -> EpisodeMeta:
        """A copy with `created` set to now (UTC) if it was empty."""
        if self.created:
            return self
        return replace(self, created=datetime.now(timezone.utc).isoformat(timespec="seconds"))

    @property
    def success(self) -> bool | None:
        value = self.metrics.get("success")
        return None if value is None else bool(value)

    def to_attrs(self) -> dict:
        d = asdict(self)
        d["joint_names"] = json.dumps(list(self.joint_names))
        d["metrics"] = json.dumps(self.metrics, sort_keys=True, default=_json_default)
        d["absent_channels"] = json.dumps(list(self.absent_channels))
        d["assist_table"] = json.dumps([list(p) for p in self.assist_table])
        d["tags"] = json.dumps(list(self.tags))
        return d


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"metrics value {x!r} of type {type(x).__name__} is not JSON-serialisable")


# --- writing: one tick -> one Frame -> datasets ---------------------------------------------------
@dataclass(frozen=True)
class Measurement:
    """What was measured when a tick began: what its assist mode acted on.

    state:            the hand's `HandState`
    wrist_pose:       (pos (3,) m, quat (4,) wxyz) of the wrist, or None where none is measured
    fingertip_forces: (n_fingers,) N, privileged normal contact force per fingertip (sim only)
    goal:             (9,) task-level goal pose (position + 6D rotation), or None
    observation:      the scene's `observation()` (sim only), stored as `sim/obs_<key>`
    mj_state:         (qpos (nq,), mocap (nmocap, 7)) of the whole simulation (sim only), stored as
                      `sim/mj_qpos` and `sim/mj_mocap`: enough to draw the tick again (replay)
    """

    state: HandState
    wrist_pose: tuple[np.ndarray, np.ndarray] | None = None
    fingertip_forces: np.ndarray | None = None
    goal: np.ndarray | None = None
    observation: Mapping | None = None
    mj_state: tuple[np.ndarray, np.ndarray] | None = None


_MAY_BE_NONE = ("wrist_pos", "wrist_quat", "wrist_target_pos", "wrist_target_quat", "goal", "intent")


def _vec(x) -> np.ndarray:
    return np.array(x, dtype=DTYPE, copy=True)


@dataclass(frozen=True)
class Frame:
    """One recorded tick. Arrays are copied on construction (the caller may reuse its buffers).

    t:                  s, stamp of the measured state
    q, dq, current:     (n,) measured rad, rad/s, raw current in the hand's unit
    q_cmd:              (n,) rad, the operator's target (the CRP label)
    q_ref:              (n,) rad, the target actually sent
    wrist_pos/quat:     (3,) m / (4,) wxyz, measured wrist pose; None where not measured
    wrist_target_pos/quat: (3,) m / (4,) wxyz, wrist target sent; None where none was sent
    goal:               (9,) task-level goal pose (position + 6D rotation) or None
    sim:                privileged sim-only arrays by `/sim` name (fixed shapes within an episode)
    intent:             (n,) rad, the operator's own command where a demonstrator records it apart
                        from the corrected q_cmd (scenes.corrective, recipe "split"), else None
    assist:             (mode, checkpoint) that produced the tick's command (mode one of
                        ASSIST_MODES, checkpoint "" for none), or None where the writer does not
                        say (then the episode's `assist_mode` attribute stands for every frame)

    Build it with `make_frame`, which names the `/sim` entries as the schema does.
    """

    t: float
    q: np.ndarray
    dq: np.ndarray
    current: np.ndarray
    q_cmd: np.ndarray
    q_ref: np.ndarray
    wrist_pos: np.ndarray | None
    wrist_quat: np.ndarray | None
    wrist_target_pos: np.ndarray | None
    wrist_target_quat: np.ndarray | None
    goal: np.ndarray | None = None
    sim: dict = field(default_factory=dict)
    intent: np.ndarray | None = None
    assist: tuple[str, str] | None = None

    def __post_init__(self) -> None:
        if self.assist is not None:
            object.__setattr__(self, "assist", check_assist(self.assist, f"frame at t={self.t}"))
        for name in ("q", "dq", "current", "q_cmd", "q_ref", *_MAY_BE_NONE):
            value = getattr(self, name)
            if value is None and name not in _MAY_BE_NONE:
                raise EpisodeError(f"frame at t={self.t}: {name} is None; it is always measured or sent")
            if value is not None:
                object.__setattr__(self, name, _vec(value))
        object.__setattr__(self, "sim", {k: _vec(v) for k, v in self.sim.items()})

    @property
    def wrist_target(self) -> np.ndarray | None:
        """(7,) position (m) + quaternion (wxyz) of the wrist target sent, or None."""
        if (self.wrist_target_pos is None) != (self.wrist_target_quat is None):
            raise EpisodeError(f"frame at t={self.t}: wrist target position and quaternion come together")
        if self.wrist_target_pos is None:
            return None
        return np.concatenate([self.wrist_target_pos, self.wrist_target_quat])


def sim_observation_entries(observation: Mapping) -> dict[str, np.ndarray]:
    """A scene's `observation()` -> `/sim` entries `obs_<key>`: every numeric entry with
    1..SIM_OBS_MAX_VALUES values, as float64 (labels and other non-numeric entries are left out)."""
    out: dict[str, np.ndarray] = {}
    for key, value in observation.items():
        try:
            arr = np.asarray(value, dtype=DTYPE)
        except (TypeError, ValueError):
            continue  # labels have no place in an array file
        if 0 < arr.size <= SIM_OBS_MAX_VALUES:  # empty arrays have no HDF5 chunk shape
            out[f"{SIM_OBS_PREFIX}{key}"] = arr
    return out


def make_frame(
    measured: Measurement,
    *,
    q_cmd: np.ndarray,
    q_sent: np.ndarray,
    wrist_target: tuple[np.ndarray, np.ndarray] | None,
    intent: np.ndarray | None = None,
    assist: tuple[str, str] | None = None,
) -> Frame:
    """The frame of one tick: what it acted on (`measured`) and what it issued.

    q_cmd: (n,) rad, the operator's command; q_sent: (n,) rad, the target the hand actually got
    (`Hand.command`'s return); wrist_target: (pos (3,) m, quat (4,) wxyz) sent, or None;
    intent: (n,) rad, the operator's uncorrected command where it differs from q_cmd, or None;
    assist: (mode, checkpoint) that issued the command (`Frame.assist`).
    """
    sim: dict[str, np.ndarray] = {}
    if measured.fingertip_forces is not None:
        sim[SIM_FINGERTIP_FORCES] = measured.fingertip_forces
    if measured.observation is not None:
        sim.update(sim_observation_entries(measured.observation))
    if measured.mj_state is not None:
        sim[SIM_MJ_QPOS], sim[SIM_MJ_MOCAP] = measured.mj_state
    wrist = measured.wrist_pose if measured.wrist_pose is not None else (None, None)
    target = wrist_target if wrist_target is not None else (None, None)
    s = measured.state
    return Frame(
        t=s.stamp,
        q=s.q,
        dq=s.dq,
        current=s.current,
        q_cmd=q_cmd,
        q_ref=q_sent,
        wrist_pos=wrist[0],
        wrist_quat=wrist[1],
        wrist_target_pos=target[0],
        wrist_target_quat=target[1],
        goal=measured.goal,
        sim=sim,
        intent=intent,
        assist=assist,
    )


def columns(frames: Sequence[Frame]) -> dict[str, np.ndarray]:
    """Stack frames into the episode's datasets (keys of `CHANNELS` and `sim/<name>`).

    A channel that is None in every frame is left out (the writer checks that against the
    episode's `absent_channels`); None in only some frames is an EpisodeError. `assist` comes as
    a list of (mode, checkpoint) pairs, which `EpisodeWriter.append` numbers.
    """
    if not frames:
        raise EpisodeError("columns() needs at least one frame")
    cols: dict[str, np.ndarray] = {}
    for ch in CHANNELS:
        values = [getattr(f, ch.frame_field) for f in frames]
        missing = sum(v is None for v in values)
        if missing == len(values):
            continue
        if missing:
            raise EpisodeError(f"frames carry {ch.key!r} in some ticks and not in others ({missing} lack it)")
        if ch.key == ASSIST_KEY:
            cols[ch.key] = list(values)
            continue
        cols[ch.key] = np.asarray(values, dtype=DTYPE) if ch.shape == () else np.stack(values)
    names = frames[0].sim.keys()
    if any(len(f.sim) != len(names) for f in frames):
        raise EpisodeError(f"frames disagree on their sim entries (first frame: {sorted(names)})")
    for name in names:
        try:
            cols[f"{SIM_GROUP}/{name}"] = np.stack([f.sim[name] for f in frames])
        except (KeyError, ValueError) as exc:
            raise EpisodeError(
                f"sim entry {name!r} missing or changing shape between frames: {exc}"
            ) from None
    return cols


def check_writable(meta: EpisodeMeta, where: str = "episode") -> None:
    """Raise EpisodeError unless `meta` may be written now: current schema, a known assist mode."""
    if meta.schema_version != SCHEMA_VERSION:
        raise EpisodeError(f"{where}: writes schema {SCHEMA_VERSION}, meta says {meta.schema_version}")
    if meta.assist_mode not in ASSIST_MODES:
        raise EpisodeError(f"{where}: assist_mode {meta.assist_mode!r} is not one of {list(ASSIST_MODES)}")


class EpisodeWriter:
    """Appends batches of datasets (`columns`) to an episode file; they are created on the first.

    `append({key: (b, ...) array})` takes every required channel, every `absent_ok` channel
    unless `meta.absent_channels` lists it (then it must not come), optionally the goal and
    `sim/<name>`; the set of keys is fixed by the first batch. Not thread-safe: one writer
    thread owns it.
    """

    def __init__(self, path: str | Path, meta: EpisodeMeta):
        self.path = Path(path)
        check_writable(meta, str(self.path))
        self.meta = meta.stamped()
        self._n = len(self.meta.joint_names)
        self._file = h5py.File(self.path, "w")
        self._set_attrs(self.meta)
        self._datasets: dict[str, h5py.Dataset] = {}
        self.n_frames = 0

    def _set_attrs(self, meta: EpisodeMeta) -> None:
        for key, value in meta.to_attrs().items():
            self._file.attrs[key] = value

    def _create(self, batch: dict[str, np.ndarray]) -> None:
        absent = set(self.meta.absent_channels)
        expected = {c.key for c in CHANNELS if c.presence == REQUIRED or c.presence == ABSENT_OK}
        missing = sorted(expected - absent - set(batch))
        if missing:
            raise EpisodeError(
                f"{self.path}: first batch lacks datasets {missing} (a channel that was not measured "
                "must be listed in the episode's absent_channels)"
            )
        if self.meta.assist_table and ASSIST_KEY not in batch:
            raise EpisodeError(
                f"{self.path}: the meta has an assist_table but the first batch lacks {ASSIST_KEY!r}"
            )
        listed = sorted(absent & set(batch))
        if listed:
            raise EpisodeError(f"{self.path}: datasets {listed} were given but absent_channels lists them")
        for key, arr in batch.items():
            ch = CHANNEL.get(key)
            if ch is None:
                if not key.startswith(SIM_GROUP + "/"):
                    raise EpisodeError(f"{self.path}: unknown dataset {key!r}")
                name = key[len(SIM_GROUP) + 1 :]
                if name in SIM_ALIASES:
                    raise EpisodeError(
                        f"{self.path}: {key!r} is the old name of '{SIM_GROUP}/{SIM_ALIASES[name]}'"
                    )
            elif arr.shape[1:] != ch.frame_shape(self._n):
                raise EpisodeError(
                    f"{self.path}: {key} rows have shape {arr.shape[1:]}, expected {ch.frame_shape(self._n)}"
                )
            self._datasets[key] = self._file.create_dataset(
                key,
                shape=(0, *arr.shape[1:]),
                maxshape=(None, *arr.shape[1:]),
                chunks=(CHUNK_ROWS, *arr.shape[1:]),
                dtype=DTYPE,
            )

    def _number_assist(self, pairs) -> np.ndarray:
        """(b,) rows of `meta.assist_table` for (mode, checkpoint) pairs; new pairs get new rows,
        and the attribute is rewritten before the batch is flushed (a partial file stays whole)."""
        table = list(self.meta.assist_table)
        rows = np.empty(len(pairs), dtype=DTYPE)
        for i, pair in enumerate(pairs):
            pair = check_assist(pair, f"{self.path}: batch row {i}")
            if pair not in table:
                table.append(pair)
            rows[i] = table.index(pair)
        if len(table) != len(self.meta.assist_table):
            self.meta = replace(self.meta, assist_table=tuple(table))
            self._file.attrs["assist_table"] = self.meta.to_attrs()["assist_table"]
        return rows

    def append(self, batch: dict[str, np.ndarray]) -> None:
        if ASSIST_KEY in batch:
            batch = {**batch, ASSIST_KEY: self._number_assist(batch[ASSIST_KEY])}
        if not self._datasets:
            self._create(batch)
        if set(batch) != set(self._datasets):
            raise EpisodeError(
                f"{self.path}: batch keys {sorted(batch)} differ from "
                f"the first batch's {sorted(self._datasets)}"
            )
        b = {int(np.shape(a)[0]) for a in batch.values()}
        if len(b) != 1:
            raise EpisodeError(f"{self.path}: batch arrays disagree on the number of frames: {sorted(b)}")
        (rows,) = b
        start = self.n_frames
        for key, arr in batch.items():
            ds = self._datasets[key]
            if arr.shape[1:] != ds.shape[1:]:
                raise EpisodeError(
                    f"{self.path}: {key} rows have shape {arr.shape[1:]}, expected {ds.shape[1:]}"
                )
            ds.resize(start + rows, axis=0)
            ds[start:] = arr
        self.n_frames = start + rows

    def flush(self) -> None:
        """Make everything appended so far durable against a crash of this process."""
        self._file.flush()

    def finish(
        self, metrics: dict | None = None, tags: Sequence[str] | None = None, note: str | None = None
    ) -> None:
        """Write the final metrics (JSON), the operator's tags and note (None: the meta's), close."""
        final = self.meta
        if metrics is not None:
            final = replace(final, metrics=dict(metrics))
        if tags is not None:
            final = replace(final, tags=tuple(tags))
        if note is not None:
            final = replace(final, note=note)
        self._set_attrs(final)
        self._file.close()

    def abort(self) -> None:
        """Close without caring about the contents (the caller deletes the file)."""
        try:
            self._file.close()
        except Exception:  # noqa: BLE001 - the file is being discarded anyway
            pass


def write_episode(path: str | Path, meta: EpisodeMeta, arrays: dict[str, np.ndarray]) -> Path:
    """Write a whole episode at once (synthetic data, tests). `arrays` keyed as in `EpisodeWriter`
    (`assist`: a list of (mode, checkpoint) pairs)."""
    writer = EpisodeWriter(path, meta)
    try:
        writer.append({k: v if k == ASSIST_KEY else np.asarray(v, dtype=DTYPE) for k, v in arrays.items()})
        writer.finish(meta.metrics)
    except BaseException:
        writer.abort()
        raise
    return writer.path


# --- reading: every file is validated against the tables above, through crp.episode_checks -------
@dataclass(frozen=True)
class AssistSegment:
    """Frames [start, stop) ran assist `mode` with `checkpoint` ("" for none)."""

    start: int
    stop: int
    mode: str
    checkpoint: str


@dataclass(frozen=True)
class Episode:
    """One demonstration read back from disk. Shapes as in `CHANNELS`; a channel the file lacks
    (an absent wrist channel, a goal the task does not have) is None."""

    path: Path
    meta: EpisodeMeta
    time: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    current: np.ndarray
    action: np.ndarray
    q_ref: np.ndarray
    wrist_pos: np.ndarray | None = None
    wrist_quat: np.ndarray | None = None
    wrist_target: np.ndarray | None = None
    goal: np.ndarray | None = None
    intent: np.ndarray | None = None
    assist: np.ndarray | None = None  # (T,) rows of meta.assist_table; None: meta.assist_mode throughout
    sim: dict = field(default_factory=dict)

    def assist_segments(self) -> list[AssistSegment]:
        """The runs of one (mode, checkpoint), in order; a file without `/assist` (written before
        the mode was stored per frame, or by a writer that does not give it) is one run of its
        `assist_mode` and `checkpoint` attributes."""
        if self.assist is None:
            return [AssistSegment(0, self.n_frames, self.meta.assist_mode, self.meta.checkpoint)]
        rows = self.assist.astype(np.int64)
        starts = [0, *(np.flatnonzero(np.diff(rows)) + 1).tolist()]
        ends = [*starts[1:], self.n_frames]
        return [AssistSegment(a, b, *self.meta.assist_table[rows[a]]) for a, b in zip(starts, ends)]

    def mode_per_frame(self) -> list[str]:
        """(T,) the assist mode that produced each frame's command."""
        return [s.mode for s in self.assist_segments() for _ in range(s.start, s.stop)]

    @property
    def n_frames(self) -> int:
        return int(self.time.shape[0])

    @property
    def duration(self) -> float:
        """s, from the first to the last frame plus one control period."""
        return self.n_frames / self.meta.control_hz if self.n_frames else 0.0


_PARSE = {"int": checks.as_int, "float": checks.as_float, "str": checks.as_str, "bool": checks.as_bool}
_OPTIONAL_ATTRS = ("recovered", "assist_table", "tags", "note")  # absent: False, [], [], ""


def _read_attrs(f: h5py.File, path: Path) -> dict:
    """The root attributes parsed to their `ATTRIBUTES` type; a missing required one is an error."""
    where = str(path)
    raw = checks.read_attrs(f, ATTRIBUTES, where)
    out = {key: _PARSE[kind](raw[key], key, where) for key, kind in ATTRIBUTES.items() if key in raw}
    if "schema_version" not in out:
        raise MissingKeyError(f"{path}: missing attribute 'schema_version'")
    version = out["schema_version"]
    if version > SCHEMA_VERSION:
        raise SchemaVersionError(
            f"{path}: attribute 'schema_version' is {version}, newer than this code's {SCHEMA_VERSION}; "
            "update CAT Studio to read it"
        )
    if version < 1:
        raise SchemaVersionError(
            f"{path}: attribute 'schema_version' is {version}, expected 1..{SCHEMA_VERSION}"
        )
    optional = _OPTIONAL_ATTRS + (() if version >= 2 else ("absent_channels",))  # schema 1 had none
    for key in ATTRIBUTES:
        if key not in out and key not in optional:
            raise MissingKeyError(f"{path}: missing attribute {key!r}")
    return out


def _read_meta(f: h5py.File, path: Path) -> EpisodeMeta:
    where = str(path)
    a = _read_attrs(f, path)
    if a["control_hz"] <= 0:
        raise EpisodeError(f"{path}: attribute 'control_hz' is {a['control_hz']}, expected a rate > 0 (Hz)")
    metrics = checks.as_json(a["metrics"], "metrics", where, dict, "a JSON object")
    success = metrics.get("success")
    if not (
        success is None or isinstance(success, bool) or (type(success) in (int, float) and success in (0, 1))
    ):
        raise EpisodeError(
            f"{path}: attribute 'metrics' has success {checks.quote(success)}, "
            "expected true, false, 0, 1 or null"
        )
    kw = {key: a[key] for key in _STR_ATTRS}
    kw["assist_mode"] = LEGACY_ASSIST_MODES.get(kw["assist_mode"], kw["assist_mode"])
    absent = (
        checks.as_name_list(a["absent_channels"], "absent_channels", where) if "absent_channels" in a else ()
    )
    table = checks.as_json(a.get("assist_table", "[]"), "assist_table", where, list, "a JSON list")
    table = tuple(check_assist(p, f"{where}: attribute 'assist_table'") for p in table)
    tags = check_tags(checks.as_name_list(a.get("tags", "[]"), "tags", where), f"{where}: attribute 'tags'")
    note = check_note(a.get("note", ""), f"{where}: attribute 'note'")
    if len(set(table)) != len(table):
        raise EpisodeError(f"{path}: attribute 'assist_table' {[list(p) for p in table]} repeats a row")
    return EpisodeMeta(
        assist_table=table,
        tags=tags,
        note=note,
        joint_names=checks.as_name_list(a["joint_names"], "joint_names", where),
        control_hz=a["control_hz"],
        seed=a["seed"],
        metrics=metrics,
        software_version=a["software_version"],
        created=a["created"],
        schema_version=a["schema_version"],
        recovered=a.get("recovered", False),
        absent_channels=_check_absent(absent, where),
        **kw,
    )


def _check_hand(meta: EpisodeMeta, path: Path, hand: str | None) -> None:
    try:
        spec = get_hand(meta.hand)
    except UnknownHandError as exc:
        raise HandMismatchError(f"{path}: attribute 'hand': {exc}") from None
    if hand is not None and get_hand(hand).name != spec.name:
        raise HandMismatchError(
            f"{path}: attribute 'hand' is {meta.hand!r}, expected {get_hand(hand).name!r}"
        )
    if meta.joint_names != spec.joint_names:
        raise HandMismatchError(
            f"{path}: attribute 'joint_names' {list(meta.joint_names)} differs from hand {spec.name}'s "
            f"{list(spec.joint_names)}"
        )


def read_meta(path: str | Path, hand: str | None = None) -> EpisodeMeta:
    """Only the attributes of an episode file, validated (cheap: no arrays read)."""
    path = Path(path)
    with checks.open_file(path) as f:
        meta = _read_meta(f, path)
    _check_hand(meta, path, hand)
    return meta


def _channel_datasets(
    f: h5py.File, path: Path, meta: EpisodeMeta, groups: dict
) -> dict[str, h5py.Dataset | None]:
    """The `CHANNELS` datasets, checked for presence and per-frame shape (nothing read yet)."""
    n = len(meta.joint_names)
    found: dict[str, h5py.Dataset | None] = {}
    for ch in CHANNELS:
        ds = checks.find_dataset(f, ch.key, str(path), groups)
        absent = ch.key in meta.absent_channels
        if ds is None:
            if ch.presence == REQUIRED or (ch.presence == ABSENT_OK and not absent):
                raise MissingKeyError(f"{path}: missing dataset {ch.key!r}")
            found[ch.key] = None
            continue
        if absent:
            raise EpisodeError(
                f"{path}: dataset {ch.key!r} is present but attribute 'absent_channels' lists it"
            )
        want = ch.frame_shape(n)
        if ds.ndim != 1 + len(want) or ds.shape[1:] != want:
            raise EpisodeError(f"{path}: dataset {ch.key!r} has shape {ds.shape}, expected (T, *{want})")
        found[ch.key] = ds
    return found


def _sim_datasets(f: h5py.File, path: Path, groups: dict) -> dict[str, h5py.Dataset]:
    """`/sim/<name>` datasets by their current name (schema 1 aliases renamed), shape (T, ...)."""
    group = checks.find_node(f, SIM_GROUP, str(path), groups)
    if group is None:
        return {}
    if not isinstance(group, h5py.Group):
        raise EpisodeError(f"{path}: {SIM_GROUP!r} is a dataset, expected a group of sim-only datasets")
    try:
        names = list(group.keys())
    except (OSError, ValueError, TypeError) as exc:
        raise EpisodeError(f"{path}: cannot list {SIM_GROUP!r} ({exc})") from None
    found: dict[str, h5py.Dataset] = {}
    for name in names:
        key = SIM_ALIASES.get(name, name)
        if key in found or (key != name and key in names):
            raise EpisodeError(f"{path}: both '{SIM_GROUP}/{name}' and its new name '{SIM_GROUP}/{key}'")
        ds = checks.find_dataset(f, f"{SIM_GROUP}/{name}", str(path), groups)
        if ds.ndim < 1:
            raise EpisodeError(f"{path}: dataset '{SIM_GROUP}/{name}' has shape (), expected (T, ...)")
        found[key] = ds
    return found


def _check_assist_rows(rows: np.ndarray | None, meta: EpisodeMeta, path: Path) -> None:
    n = len(meta.assist_table)
    if rows is None:
        if n:
            raise MissingKeyError(
                f"{path}: attribute 'assist_table' has {n} rows but dataset {ASSIST_KEY!r} is missing"
            )
        return
    bad = (rows != np.round(rows)) | (rows < 0) | (rows >= n)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise EpisodeError(
            f"{path}: dataset {ASSIST_KEY!r} frame {i} holds {float(rows[i])!r}, expected a row of attribute "
            f"'assist_table' (an integer in 0..{n - 1})"
        )


def read_episode(path: str | Path, hand: str | None = None) -> Episode:
    """Read and validate one episode file (any schema version up to SCHEMA_VERSION).

    hand: when given, the episode must belong to this hand (registry name or alias).
    The one validation of an episode file (inspect, training and the studio's Retrain use it):
    attributes of the `ATTRIBUTES` types (control_hz > 0, metrics a JSON object), every
    `CHANNELS` dataset present as its presence says, with its per-frame shape, at least one frame,
    the same number of frames everywhere, finite values outside `/sim`, strictly increasing time;
    the file is read through `crp.episode_checks` (no links out of the file, no declared size beyond
    what it stores). Raises only EpisodeError and its subclasses (MissingKeyError,
    SchemaVersionError, HandMismatchError), each naming the file, the key and what was expected.
    """
    path = Path(path)
    where = str(path)
    with checks.open_file(path) as f:
        meta = _read_meta(f, path)
        _check_hand(meta, path, hand)
        groups: dict = {}  # each group of the file checked and opened once
        datasets = {k: ds for k, ds in _channel_datasets(f, path, meta, groups).items() if ds is not None}
        sim_datasets = _sim_datasets(f, path, groups)
        T = datasets["time"].shape[0]
        if T == 0:
            raise EpisodeError(f"{path}: dataset 'time' has 0 frames, expected at least 1")
        named = list(datasets.items()) + [(f"{SIM_GROUP}/{k}", ds) for k, ds in sim_datasets.items()]
        for key, ds in named:  # before reading anything: a wrong length costs no allocation
            if ds.shape[0] != T:
                raise EpisodeError(f"{path}: dataset {key!r} has {ds.shape[0]} frames, 'time' has {T}")
        arrays = {key: checks.read_array(ds, key, where) for key, ds in datasets.items()}
        sim = {k: checks.read_array(ds, f"{SIM_GROUP}/{k}", where) for k, ds in sim_datasets.items()}
    for key, arr in arrays.items():  # /sim is privileged and may hold NaN (e.g. no object in view)
        if not np.all(np.isfinite(arr)):
            raise EpisodeError(f"{path}: dataset {key!r} holds non-finite values")
    if T > 1 and not np.all(np.diff(arrays["time"]) > 0):
        raise EpisodeError(f"{path}: dataset 'time' is not strictly increasing")
    _check_assist_rows(arrays.get(ASSIST_KEY), meta, path)
    fields = {CHANNEL[k].field: arrays.get(k) for k in CHANNEL}
    return Episode(path=path, meta=meta, sim=sim, **fields)


__all__ = [
    "ABSENT_OK",
    "ASSIST_KEY",
    "AssistSegment",
    "ASSIST_MODES",
    "CURRENT_GUARD",
    "ATTRIBUTES",
    "CHANNELS",
    "CRP_CURRENT",
    "CRP_NO_CURRENT",
    "Channel",
    "Episode",
    "EpisodeError",
    "EpisodeMeta",
    "EpisodeWriter",
    "Frame",
    "HandMismatchError",
    "Measurement",
    "MissingKeyError",
    "OPTIONAL",
    "REQUIRED",
    "RETARGETING",
    "SCHEMA_VERSION",
    "SIM_FINGERTIP_FORCES",
    "SIM_MJ_MOCAP",
    "SIM_MJ_QPOS",
    "SchemaVersionError",
    "WRIST_CHANNELS",
    "check_assist",
    "check_note",
    "check_tags",
    "check_writable",
    "columns",
    "make_frame",
    "parse_tags",
    "read_episode",
    "read_meta",
    "sim_observation_entries",
    "write_episode",
]
