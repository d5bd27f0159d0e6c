"""Episodes -> the paper's training samples (appendix "Data Preprocessing").

Per episode of T frames, n hand joints:
- intent velocity v_t = q_cmd[t] - q_cmd[t-1], v_0 = 0 (the paper's layouts never see q_cmd itself;
  the `_cmd` layouts also see the command's position, see below);
- observation frames from `observation_frame(layout, ...)`, the one function the
  runtime policy also calls; layouts (feature order within a frame):
    teleop             [v_intent (n), q (n), I (n)]
    teleop_no_current  [v_intent (n), q (n)]
    teleop_wrist       [v_intent (n), q (n), wrist_pos (3), wrist_rot6d (6), I (n)]
    teleop_wrist_no_current [v_intent (n), q (n), wrist_pos (3), wrist_rot6d (6)]
    teleop_wrist_cmd   [v_intent (n), q_intent (n), q (n), wrist_pos (3), wrist_rot6d (6), I (n)]
    teleop_wrist_cmd_no_current [v_intent (n), q_intent (n), q (n), wrist_pos (3), wrist_rot6d (6)]
    policy             [q (n), wrist_pos (3), wrist_rot6d (6), I (n), goal (9)]
    policy_no_current  [q (n), wrist_pos (3), wrist_rot6d (6), goal (9)]
  (policy and teleop_wrist q_robot = hand q + wrist pose, the paper's hand + arm state; 6D rotation =
  first two columns of the rotation matrix);
- the `_cmd` layouts (not the paper's; issue "The foam cup survives") add the operator's command
  itself, q_intent, from the same stream as v: a model that only sees v must add up the intent to
  follow a slow command, and a model taught to hold still at zero intent then stops following slow
  intent too (measured: README, "Known problem"). With the position, "follow the command in free
  space" and "hold at zero intent" need no integration, and the label's departure from the command
  in contact (the correction) is a function of q, I and the command;
- intent velocity source (`intent_from`): "command" (the paper's: from /action, the executed
  operator command that is also the label) or "intent" (from /intent, the operator's own command
  before a demonstrator's correction, scenes.corrective recipe "split"; the label stays /action);
- action frames: teleop layouts q_cmd (n); policy layouts [q_cmd (n), wrist target pos (3), rot6d (6)];
- action reference (`action_ref`): "absolute" (the paper's: the chunk's joint targets as they are)
  or "relative" (each chunk entry's hand joints minus the measured q at the chunk's first frame,
  the window's last frame: the model predicts the offset from where the hand is, the PD error
  that sets the grip force, so its normalized range is that offset's (~0.5 rad) rather than the
  joint range's (~2-3 rad); wrist targets stay absolute), or "command" (teleop layouts: minus the
  operator's command at the chunk's first frame, from the intent stream `intent_from` names: the
  model predicts its correction of the operator, 0 = follow them, so following in free space and
  holding still at zero intent are its default rather than something to learn; not the paper's).
  `crp.policy` adds the q (or command) of the tick a chunk was predicted at back before it
  aggregates; the choice is stored with the normalization;
- observation windows o[t-H+1 .. t], padded at the start by repeating frame 0;
- action chunks a[t .. t+K-1]. At the episode end the chunk is padded by
  repeating the last action (as ACT does): the hand holds its final command, and
  the final holding phase stays in the training set. One sample per frame t;
- smoothed current label at t: median filter (5) then uniform filter (5) along
  time per joint, nearest padding (scipy.ndimage);
- small-motion filter (`motion_eps`, meant for policy datasets): keep sample t only if
  max_k ||a[t+k] - a[t]||_2 > eps over its (un-normalized) action chunk;
- min-max normalization to [-1, 1] per feature, statistics from the training
  split's frames only; a dimension with range < 1e-6 gets unit range;
- 80/20 split by episode (never mixing frames of one episode), seeded;
- an episode whose `absent_channels` lists a dataset the layout needs (`Layout.datasets`: a real
  hand's take has no wrist, which policy layouts observe) is refused with AbsentChannelError,
  naming the file and the channel; nothing is filled in.

Manifest hash: sha256 over the sorted (file name, size, sha256 of content) of
every episode file used, so a checkpoint names exactly the data it saw
(renaming a folder keeps the hash, editing a file changes it).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import median_filter, uniform_filter1d
from scipy.spatial.transform import Rotation

from crp.episode import Episode, HandMismatchError, MissingKeyError, read_episode  # noqa: F401 (tests import it here)
from crp.episode_scan import InvalidEpisode, InvalidEpisodesError, scan_episodes
from hands.errors import CatStudioError
from hands.spec import get_hand

MEDIAN_K = 5
UNIFORM_K = 5
MIN_RANGE = 1e-6
POSE_DIM = 9  # position (3) + 6D rotation (6)


class DatasetError(CatStudioError):
    """A dataset cannot be built (no files, bad layout, too few episodes for a split)."""


class AbsentChannelError(DatasetError):
    """A layout needs a channel that an episode marks as not measured (`absent_channels`)."""


@dataclass(frozen=True)
class Layout:
    """Which signals an observation frame holds (see the module docstring for the order)."""

    name: str
    intent: bool  # operator intent velocity (teleop)
    current: bool  # raw motor current
    policy: bool  # wrist pose in q_robot, goal pose in obs, wrist target in the action
    wrist: bool = False  # teleop: the wrist pose in q_robot (the paper's hand + arm state)
    command: bool = False  # teleop: the operator's command position q_intent as well as its velocity

    @property
    def observes_wrist(self) -> bool:
        return self.policy or self.wrist

    def obs_dim(self, n_joints: int) -> int:
        n = n_joints
        return (
            (n if self.intent else 0)
            + (n if self.command else 0)
            + n
            + (POSE_DIM if self.observes_wrist else 0)
            + (POSE_DIM if self.policy else 0)
            + (n if self.current else 0)
        )

    def act_dim(self, n_joints: int) -> int:
        return n_joints + (POSE_DIM if self.policy else 0)

    @property
    def datasets(self) -> tuple[str, ...]:
        """The episode datasets (crp.episode.CHANNELS keys) its samples are built from."""
        keys = ("observations/qpos", "observations/current", "action")  # current: the aux label
        if self.observes_wrist:
            keys += ("observations/wrist_pos", "observations/wrist_quat")
        if self.policy:
            keys += ("observations/goal", "wrist_target")
        return keys


LAYOUTS: dict[str, Layout] = {
    "teleop": Layout("teleop", intent=True, current=True, policy=False),
    "teleop_no_current": Layout("teleop_no_current", intent=True, current=False, policy=False),
    "teleop_wrist": Layout("teleop_wrist", intent=True, current=True, policy=False, wrist=True),
    "teleop_wrist_no_current": Layout(
        "teleop_wrist_no_current", intent=True, current=False, policy=False, wrist=True
    ),
    "teleop_wrist_cmd": Layout(
        "teleop_wrist_cmd", intent=True, current=True, policy=False, wrist=True, command=True
    ),
    "teleop_wrist_cmd_no_current": Layout(
        "teleop_wrist_cmd_no_current", intent=True, current=False, policy=False, wrist=True, command=True
    ),
    "policy": Layout("policy", intent=False, current=True, policy=True),
    "policy_no_current": Layout("policy_no_current", intent=False, current=False, policy=True),
}


def get_layout(layout: str | Layout) -> Layout:
    if isinstance(layout, Layout):
        return layout
    try:
        return LAYOUTS[layout]
    except KeyError:
        raise DatasetError(
            f"unknown observation layout {layout!r}; available: {', '.join(LAYOUTS)}"
        ) from None


# --- per-frame features -----------------------------------------------------------------
def quat_to_rot6d(quat_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz quaternion -> (..., 6): the rotation matrix's first two columns, [c0, c1]."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    flat = q.reshape(-1, 4)
    R = Rotation.from_quat(flat[:, [1, 2, 3, 0]]).as_matrix()  # scipy is xyzw; normalizes
    return np.concatenate([R[:, :, 0], R[:, :, 1]], axis=-1).reshape(*q.shape[:-1], 6)


def rot6d_to_quat(rot6d: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 4) wxyz, Gram-Schmidt on the two columns (inverse of `quat_to_rot6d`)."""
    r = np.asarray(rot6d, dtype=np.float64).reshape(-1, 6)
    a, b = r[:, :3], r[:, 3:]
    c0 = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(c0 * b, axis=-1, keepdims=True) * c0
    c1 = b / np.linalg.norm(b, axis=-1, keepdims=True)
    R = np.stack([c0, c1, np.cross(c0, c1)], axis=-1)
    xyzw = Rotation.from_matrix(R).as_quat()
    return xyzw[:, [3, 0, 1, 2]].reshape(*np.shape(rot6d)[:-1], 4)


def _need(name: str, x, layout: Layout, width: int) -> np.ndarray:
    if x is None:
        raise DatasetError(f"layout {layout.name} needs {name!r} for an observation frame")
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape[-1:] != (width,):
        raise DatasetError(f"layout {layout.name}: {name} has shape {arr.shape}, expected (..., {width})")
    return arr


def observation_frame(
    layout: str | Layout,
    *,
    q: np.ndarray,
    current: np.ndarray | None = None,
    v_intent: np.ndarray | None = None,
    q_intent: np.ndarray | None = None,
    wrist_pos: np.ndarray | None = None,
    wrist_quat: np.ndarray | None = None,
    goal: np.ndarray | None = None,
) -> np.ndarray:
    """Un-normalized observation features for one frame (n,) -> (D,), or a stack (..., n) -> (..., D).

    q (rad), current (raw unit), v_intent (rad per tick), q_intent (rad, the command whose change
    v_intent is), wrist_pos (m), wrist_quat (wxyz),
    goal (9,). Inputs a layout does not use are ignored, so a caller may always pass everything.
    """
    lay = get_layout(layout)
    q = np.asarray(q, dtype=np.float64)
    n = q.shape[-1]
    parts = []
    if lay.intent:
        parts.append(_need("v_intent", v_intent, lay, n))
    if lay.command:
        parts.append(_need("q_intent", q_intent, lay, n))
    parts.append(q)
    if lay.observes_wrist:
        parts.append(_need("wrist_pos", wrist_pos, lay, 3))
        parts.append(quat_to_rot6d(_need("wrist_quat", wrist_quat, lay, 4)))
    if lay.current:
        parts.append(_need("current", current, lay, n))
    if lay.policy:
        parts.append(_need("goal", goal, lay, POSE_DIM))
    return np.concatenate(parts, axis=-1)


def action_frame(
    layout: str | Layout, *, q_cmd: np.ndarray, wrist_target: np.ndarray | None = None
) -> np.ndarray:
    """Un-normalized action (CRP label) (..., n) -> (..., A); policy layouts add the wrist
    target (..., 7) pos + wxyz as pos + 6D rotation."""
    lay = get_layout(layout)
    q_cmd = np.asarray(q_cmd, dtype=np.float64)
    if not lay.policy:
        return q_cmd
    wt = _need("wrist_target", wrist_target, lay, 7)
    return np.concatenate([q_cmd, wt[..., :3], quat_to_rot6d(wt[..., 3:])], axis=-1)


def intent_velocity(q_cmd: np.ndarray) -> np.ndarray:
    """(T, n) operator targets -> (T, n) per-tick change, v_0 = 0."""
    q_cmd = np.asarray(q_cmd, dtype=np.float64)
    v = np.zeros_like(q_cmd)
    v[1:] = q_cmd[1:] - q_cmd[:-1]
    return v


def smooth_current(current: np.ndarray) -> np.ndarray:
    """(T, n) raw current -> (T, n) label: median (k=5) then uniform (k=5) along time, nearest padding."""
    med = median_filter(np.asarray(current, dtype=np.float64), size=(MEDIAN_K, 1), mode="nearest")
    return uniform_filter1d(med, size=UNIFORM_K, axis=0, mode="nearest")


def history_windows(frames: np.ndarray, H: int) -> np.ndarray:
    """(T, D) -> (T, H, D): window t holds frames t-H+1 .. t, frame 0 repeated before the start."""
    T = frames.shape[0]
    idx = np.clip(np.arange(T)[:, None] + np.arange(-H + 1, 1)[None, :], 0, None)
    return frames[idx]


def action_chunks(actions: np.ndarray, K: int) -> np.ndarray:
    """(T, A) -> (T, K, A): chunk t holds actions t .. t+K-1, the last action repeated past the end."""
    T = actions.shape[0]
    idx = np.clip(np.arange(T)[:, None] + np.arange(K)[None, :], None, T - 1)
    return actions[idx]


def motion_mask(chunks: np.ndarray, eps: float) -> np.ndarray:
    """(N, K, A) -> (N,) bool: max_k ||a[k] - a[0]||_2 > eps (the paper's small-motion filter)."""
    disp = np.linalg.norm(chunks - chunks[:, :1], axis=-1).max(axis=1)
    return disp > eps


def relative_to_q(chunks: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(T, K, A) absolute chunks, (T, n) measured q (or, for `action_ref="command"`, the command)
    -> the chunks with their first n (hand joint) columns minus q at each chunk's first frame
    (`action_ref="relative"`); the input is untouched."""
    out = np.array(chunks, dtype=np.float64)
    n = np.shape(q)[-1]
    out[..., :n] -= np.asarray(q, dtype=np.float64)[:, None, :]
    return out


ACTION_REFS = ("absolute", "relative", "command")


# --- normalization ----------------------------------------------------------------------
@dataclass(frozen=True)
class MinMax:
    """Per-dimension min-max map to [-1, 1]; `lo`, `hi` are (D,)."""

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> MinMax:
        flat = np.asarray(x, dtype=np.float64).reshape(-1, np.shape(x)[-1])
        if flat.shape[0] == 0:
            raise DatasetError("cannot fit normalization statistics on zero samples")
        return cls(lo=flat.min(axis=0), hi=flat.max(axis=0))

    @property
    def scale(self) -> np.ndarray:
        """hi - lo, with unit range where the range is below 1e-6 (constant dimensions)."""
        rng = self.hi - self.lo
        return np.where(rng < MIN_RANGE, 1.0, rng)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return 2.0 * (np.asarray(x) - self.lo) / self.scale - 1.0

    def denormalize(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x) + 1.0) / 2.0 * self.scale + self.lo

    def to_dict(self) -> dict:
        return {"lo": self.lo.tolist(), "hi": self.hi.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> MinMax:
        try:
            lo, hi = np.asarray(d["lo"], dtype=np.float64), np.asarray(d["hi"], dtype=np.float64)
        except KeyError as exc:
            raise DatasetError(f"normalization statistics lack key {exc.args[0]!r}") from None
        if lo.shape != hi.shape or lo.ndim != 1:
            raise DatasetError(
                f"normalization statistics: lo {lo.shape} and hi {hi.shape} must be equal (D,)"
            )
        return cls(lo=lo, hi=hi)


@dataclass(frozen=True)
class Normalization:
    """Statistics of the training split: observation features, actions, smoothed current labels."""

    obs: MinMax
    action: MinMax
    current: MinMax

    action_ref: str = "absolute"  # ACTION_REFS: how action chunks are expressed (module docstring)

    def __post_init__(self) -> None:
        if self.action_ref not in ACTION_REFS:
            raise DatasetError(
                f"unknown action reference {self.action_ref!r}; available: {', '.join(ACTION_REFS)}"
            )

    @property
    def relative(self) -> bool:
        """The hand joints of a chunk are offsets (from q or from the command), not targets."""
        return self.action_ref != "absolute"

    def to_dict(self) -> dict:
        d = {"obs": self.obs.to_dict(), "action": self.action.to_dict(), "current": self.current.to_dict()}
        if self.relative:  # absolute checkpoints keep the key set they always had
            d["action_ref"] = self.action_ref
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Normalization:
        missing = [k for k in ("obs", "action", "current") if k not in d]
        if missing:
            raise DatasetError(f"normalization statistics lack keys {missing}")
        stats = {k: MinMax.from_dict(d[k]) for k in ("obs", "action", "current")}
        return cls(**stats, action_ref=str(d.get("action_ref", "absolute")))


# --- dataset ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Samples:
    """Normalized training samples (float32).

    obs (N, H, D), action (N, K, A), current (N, n) smoothed label at the window's last frame,
    episode (N,) index into `Dataset.episodes`.
    """

    obs: np.ndarray
    action: np.ndarray
    current: np.ndarray
    episode: np.ndarray

    def __len__(self) -> int:
        return int(self.obs.shape[0])


@dataclass(frozen=True)
class Dataset:
    layout: str
    hand: str
    joint_names: tuple[str, ...]
    current_unit: str
    H: int
    K: int
    obs_dim: int
    act_dim: int
    train: Samples
    eval: Samples
    normalization: Normalization
    manifest_hash: str
    episodes: tuple[str, ...]  # every file used, sorted; Samples.episode indexes this
    train_episodes: tuple[str, ...]
    eval_episodes: tuple[str, ...]
    skipped: tuple[InvalidEpisode, ...] = ()  # invalid files left out (skip_invalid=True only)


def find_episodes(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    """Episode files under the given folders/files (`*.h5`, not recursive), sorted, no duplicates."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    files: set[Path] = set()
    for p in map(Path, paths):
        if p.is_dir():
            files.update(x.resolve() for x in p.glob("*.h5") if x.is_file())
        elif p.is_file():
            files.add(p.resolve())
        else:
            raise DatasetError(f"{p}: no such episode file or folder")
    if not files:
        raise DatasetError(f"no episode files (*.h5) in {', '.join(map(str, paths))}")
    return sorted(files)


def manifest_hash(files: Sequence[Path]) -> str:
    """sha256 over sorted (file name, size, content sha256); see the module docstring."""
    h = hashlib.sha256()
    for f in sorted(files, key=lambda p: (p.name, str(p))):
        content = hashlib.sha256(Path(f).read_bytes()).hexdigest()
        h.update(f"{f.name}\0{f.stat().st_size}\0{content}\n".encode())
    return h.hexdigest()


def split_episodes(n: int, eval_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of episode indices 0..n-1 -> (train, eval), both sorted and disjoint.

    The eval share is round(eval_fraction * n), at least 1 and at most n - 1 when 0 < eval_fraction.
    """
    if not 0.0 <= eval_fraction < 1.0:
        raise DatasetError(f"eval_fraction must be in [0, 1), got {eval_fraction}")
    n_eval = 0
    if eval_fraction > 0:
        if n < 2:
            raise DatasetError(f"an eval split needs at least 2 episodes, found {n}")
        n_eval = min(max(1, int(round(eval_fraction * n))), n - 1)
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_eval:]), np.sort(perm[:n_eval])


INTENT_SOURCES = ("command", "intent")


def episode_intent(ep: Episode, intent_from: str = "command") -> np.ndarray:
    """(T, n) rad: the command stream the intent velocity is taken from (see the module docstring)."""
    if intent_from == "command":
        return ep.action
    if intent_from == "intent":
        # an episode without /intent declares that its operator's intent is its command
        # (free-space demos: nothing to correct); build_dataset refuses a set where none has one
        return ep.action if ep.intent is None else ep.intent
    raise DatasetError(f"unknown intent source {intent_from!r}; available: {', '.join(INTENT_SOURCES)}")


def episode_arrays(
    ep: Episode, layout: str | Layout, intent_from: str = "command"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One episode -> per-frame (obs (T, D), action (T, A), smoothed current (T, n)), un-normalized."""
    lay = get_layout(layout)
    absent = [k for k in lay.datasets if k in ep.meta.absent_channels]
    if absent:
        raise AbsentChannelError(
            f"{ep.path}: layout {lay.name} needs dataset {absent[0]!r}, which the episode's "
            f"'absent_channels' marks as not measured (absent: {list(ep.meta.absent_channels)})"
        )
    if lay.policy and ep.goal is None:
        raise MissingKeyError(f"{ep.path}: layout {lay.name} needs dataset 'observations/goal'")
    cmd = episode_intent(ep, intent_from) if lay.intent else None
    obs = observation_frame(
        lay,
        q=ep.qpos,
        current=ep.current,
        v_intent=intent_velocity(cmd) if lay.intent else None,
        q_intent=cmd,
        wrist_pos=ep.wrist_pos,
        wrist_quat=ep.wrist_quat,
        goal=ep.goal,
    )
    act = action_frame(lay, q_cmd=ep.action, wrist_target=ep.wrist_target)
    return obs, act, smooth_current(ep.current)


def _samples(parts: list, H: int, K: int, norm: Normalization, motion_eps: float | None, D, A, n) -> Samples:
    """Windows of `parts` [(episode index, obs, act, cur, ref)] written straight into arrays sized once
    (no list of per-episode windows to concatenate: the peak memory is the result, not twice it)."""
    keeps = [
        motion_mask(action_chunks(act, K), motion_eps) if motion_eps is not None else np.ones(len(act), bool)
        for _, _, act, _, _ in parts
    ]
    total = int(sum(int(k.sum()) for k in keeps))
    out = Samples(
        np.empty((total, H, D), np.float32),
        np.empty((total, K, A), np.float32),
        np.empty((total, n), np.float32),
        np.empty(total, np.int64),
    )
    at = 0
    for (idx, obs, act, cur, ref), keep in zip(parts, keeps):
        # normalize per frame, then window: the same values, H (K) times less arithmetic
        m = int(keep.sum())
        obs_n = norm.obs.normalize(obs).astype(np.float32)
        out.obs[at : at + m] = history_windows(obs_n, H)[keep]
        if norm.relative:  # per chunk: the offset depends on the chunk's first frame
            offsets = relative_to_q(action_chunks(act, K)[keep], ref[keep])
            out.action[at : at + m] = norm.action.normalize(offsets)
        else:
            act_n = norm.action.normalize(act).astype(np.float32)
            out.action[at : at + m] = action_chunks(act_n, K)[keep]
        out.current[at : at + m] = norm.current.normalize(cur[keep])
        out.episode[at : at + m] = idx
        at += m
    return out


def build_dataset(
    paths: str | Path | Sequence[str | Path],
    layout: str,
    H: int = 10,
    K: int = 10,
    eval_fraction: float = 0.2,
    seed: int = 0,
    motion_eps: float | None = None,
    *,
    hand: str | None = None,
    intent_from: str = "command",
    action_ref: str = "absolute",
    skip_invalid: bool = False,
) -> Dataset:
    """Read episode folders/files into normalized train/eval samples (see the module docstring).

    hand: require this hand; by default the first file's hand, and every other file must match.
    motion_eps: small-motion filter threshold on the action chunk (None: keep every chunk).
    Every file is validated by `crp.episode.read_episode` (through `crp.episode_scan.scan_episodes`),
    one episode in memory at a time:
    any invalid one raises InvalidEpisodesError listing them all, unless skip_invalid (then they are
    left out and listed in `Dataset.skipped`).
    Raises DatasetError, or the crp.episode errors naming the file and key.
    """
    lay = get_layout(layout)
    if H < 1 or K < 1:
        raise DatasetError(f"H and K must be >= 1, got H={H}, K={K}")
    if action_ref not in ACTION_REFS:
        raise DatasetError(f"unknown action reference {action_ref!r}; available: {', '.join(ACTION_REFS)}")
    if action_ref == "command" and not lay.command:
        raise DatasetError(
            "action_ref='command' needs a layout that observes the operator's command "
            f"(teleop_wrist_cmd*); {lay.name} does not"
        )
    # one episode in memory at a time: each is read, validated and turned into its per-frame
    # arrays, then dropped (a paper-size set's episodes would otherwise all be held at once)
    files, per_ep, skipped = [], [], []
    first, first_path, any_intent, failed = None, None, False, None
    all_files = find_episodes(paths)
    for ep in scan_episodes(all_files, hand=hand):
        if isinstance(ep, InvalidEpisode):
            skipped.append(ep)
            continue
        if first is None:
            first, first_path = ep.meta, ep.path
        elif ep.meta.hand != first.hand:
            raise HandMismatchError(
                f"{ep.path}: attribute 'hand' is {ep.meta.hand!r}, but {first_path.name} is {first.hand!r}"
            )
        any_intent |= ep.intent is not None
        if failed is None and not (skipped and not skip_invalid):
            try:
                # the stream a relative chunk is an offset from: q, or the operator's command
                ref = episode_intent(ep, intent_from) if action_ref == "command" else ep.qpos
                per_ep.append((*episode_arrays(ep, lay, intent_from), np.asarray(ref, np.float64)))
                files.append(ep.path)
            except CatStudioError as exc:  # raised once every file is validated (invalid ones first)
                failed = exc
    if skipped and not skip_invalid:
        raise InvalidEpisodesError(skipped, len(all_files))
    if failed is not None:
        raise failed
    if first is None:
        raise DatasetError(f"every one of the {len(skipped)} episode files is invalid; nothing to train on")
    n = len(first.joint_names)
    D, A = lay.obs_dim(n), lay.act_dim(n)
    if intent_from == "intent" and lay.intent and not any_intent:
        raise MissingKeyError(
            f"intent_from='intent', but none of the {len(files)} episodes has dataset 'intent' "
            f"(first: {first_path})"
        )
    train_idx, eval_idx = split_episodes(len(files), eval_fraction, seed)
    if action_ref != "absolute":  # the statistics of what the model predicts: the chunks' offsets
        ranges = [MinMax.fit(relative_to_q(action_chunks(per_ep[i][1], K), per_ep[i][3])) for i in train_idx]
        lo, hi = np.min([r.lo for r in ranges], axis=0), np.max([r.hi for r in ranges], axis=0)
        action_stats = MinMax(lo=lo, hi=hi)
    else:
        action_stats = MinMax.fit(np.concatenate([per_ep[i][1] for i in train_idx]))
    norm = Normalization(
        obs=MinMax.fit(np.concatenate([per_ep[i][0] for i in train_idx])),
        action=action_stats,
        current=MinMax.fit(np.concatenate([per_ep[i][2] for i in train_idx])),
        action_ref=action_ref,
    )
    train = _samples([(i, *per_ep[i]) for i in train_idx], H, K, norm, motion_eps, D, A, n)
    evals = _samples([(i, *per_ep[i]) for i in eval_idx], H, K, norm, motion_eps, D, A, n)
    if len(train) == 0:
        raise DatasetError(f"no training samples left (motion_eps={motion_eps} removed every chunk?)")
    names = tuple(str(f) for f in files)
    return Dataset(
        layout=lay.name,
        hand=get_hand(first.hand).name,
        joint_names=first.joint_names,
        current_unit=first.current_unit,
        H=H,
        K=K,
        obs_dim=D,
        act_dim=A,
        train=train,
        eval=evals,
        normalization=norm,
        manifest_hash=manifest_hash(files),
        episodes=names,
        train_episodes=tuple(names[i] for i in train_idx),
        eval_episodes=tuple(names[i] for i in eval_idx),
        skipped=tuple(skipped),
    )


__all__ = [
    "ACTION_REFS",
    "LAYOUTS",
    "AbsentChannelError",
    "Dataset",
    "DatasetError",
    "Layout",
    "MinMax",
    "Normalization",
    "Samples",
    "action_chunks",
    "action_frame",
    "build_dataset",
    "find_episodes",
    "get_layout",
    "history_windows",
    "intent_velocity",
    "manifest_hash",
    "motion_mask",
    "observation_frame",
    "quat_to_rot6d",
    "relative_to_q",
    "rot6d_to_quat",
    "smooth_current",
    "split_episodes",
]
