"""Runtime CRP policy: checkpoint + history + execution aggregation (paper appendix "Action Chunking").

Per tick `policy(state, q_cmd=..., goal=..., wrist=...)`:
1. build the frame with `crp.data.observation_frame` (the function training used), computing the
   intent velocity v = q_cmd - previous q_cmd itself (v = 0 on the first tick after `reset`);
2. normalize with the checkpoint's statistics and push it into the H-frame window (after a
   reset the first frame fills the whole window, as training pads episode starts);
3. predict a K-frame chunk (batch 1, latent zero) and aggregate, for the current tick, the
   M most recent predictions: q_exec = sum_m alpha^m q^(t-m)_t / sum_m alpha^m, m = 0 the
   newest, where q^(t-m)_t is entry m of the chunk predicted m ticks ago;
4. denormalize and clamp the hand joints to the spec's limits. A checkpoint trained with
   `action_ref="relative"` (crp.data) predicts offsets from the measured q, one trained with
   `action_ref="command"` offsets from the operator's command: each prediction gets the q (the
   command) of the tick it was made at added back before it joins the average (so every entry of
   the average is a joint target, as with absolute chunks).

Teleop layouts need `q_cmd` (teleop_wrist layouts also `wrist`); policy layouts need `goal` (9,) and
`wrist` = (pos (3,), quat wxyz (4,)), the measured wrist pose. Policy layouts also predict a wrist
target: after each call it is in `policy.wrist_target` as (pos (3,) m, quat wxyz (4,)); it is None
for teleop layouts.

Default alpha = 0.5: with M = 3 the newest prediction weighs 4/7, the oldest 1/7. The paper does
not give alpha; a short, newest-heavy average damps tick-to-tick jitter (the reason for
aggregation) while keeping most of the response to a sudden current change within one tick.

The network runs as a traced, frozen TorchScript graph: at batch 1 on a CPU the eager module
spends more time in Python dispatch than in arithmetic (about 2x slower). `jit=False` runs eager.
By default (`fast=True`) it is `crp.inference.FirstRows`, which computes only the M chunk entries
the aggregation reads, and the tick around it works on preallocated buffers with the
normalizations folded into one multiply-add each. `fast=False` is the reference tick: the
model's own forward on the whole K-chunk, `ChunkAggregator`, the `MinMax` maps; both give the
same q_ref within float32 rounding (tests/test_policy.py).
"""

from __future__ import annotations

import math
import os
import warnings
from collections import deque

import numpy as np
import torch

from crp.checkpoint import Checkpoint, check_checkpoint, load_checkpoint
from crp.data import Normalization, get_layout, observation_frame, rot6d_to_quat
from crp.errors import PolicyError
from crp.inference import FirstRows
from crp.model import CRPModel
from hands.base import HandState
from hands.spec import HandSpec, get_hand

DEFAULT_M = 3
DEFAULT_ALPHA = 0.5


class ChunkAggregator:
    """Exponential execution average over the M most recent chunk predictions.

    push(chunk (K, A)) -> (A,): the aggregated action for the tick the chunk was predicted at.
    Right after `reset` fewer than M predictions exist; the average then runs over those.
    """

    def __init__(self, K: int, M: int = DEFAULT_M, alpha: float = DEFAULT_ALPHA) -> None:
        if not 1 <= M <= K:
            raise PolicyError(f"aggregation window M must be in 1..K={K}, got {M}")
        if not (alpha > 0 and np.isfinite(alpha)):
            raise PolicyError(f"aggregation weight alpha must be a positive number, got {alpha}")
        self.K, self.M, self.alpha = K, M, float(alpha)
        self.weights = self.alpha ** np.arange(M)  # m = 0 the newest
        self._chunks: deque[np.ndarray] = deque(maxlen=M)

    def reset(self) -> None:
        self._chunks.clear()

    def push(self, chunk: np.ndarray) -> np.ndarray:
        if chunk.shape[0] != self.K:
            raise PolicyError(f"chunk has {chunk.shape[0]} frames, expected K={self.K}")
        self._chunks.appendleft(chunk)
        # chunk m was predicted m ticks ago, so its entry m is for now.
        cands = np.stack([c[m] for m, c in enumerate(self._chunks)])
        w = self.weights[: len(cands)]
        return (w[:, None] * cands).sum(axis=0) / w.sum()


class _ChunkOnly(torch.nn.Module):
    """obs (1, H, D) -> chunk (1, K, A) with latent zero: the traceable deployment path."""

    def __init__(self, model: CRPModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.model(obs).chunk


def _compile(model: CRPModel, jit: bool, rows: int | None = None):
    """The network to run per tick: obs (1, H, D) -> the (1, K, A) chunk, or with `rows` its first
    rows as (rows, A) (`FirstRows`)."""
    net = (_ChunkOnly(model) if rows is None else FirstRows(model, rows)).eval()
    if not jit:
        return net
    example = torch.zeros(1, model.cfg.H, model.cfg.obs_dim)
    with warnings.catch_warnings(), torch.no_grad():
        # torch.jit is deprecated in favour of torch.compile, which here compiles for ~20 s and
        # runs slower at batch 1; the traced graph is what meets the latency budget.
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.freeze(torch.jit.trace(net, example, check_trace=False))


def _vector(x, n: int, what: str) -> np.ndarray:
    if x is None:
        raise PolicyError(f"policy input {what} is missing")
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != (n,):
        raise PolicyError(f"policy input {what} has shape {arr.shape}, expected ({n},)")
    bad = ~np.isfinite(arr)
    if bad.any():
        raise PolicyError(f"policy input {what} is non-finite at indices {np.flatnonzero(bad).tolist()}")
    return arr


def _fast_vector(x, n: int, what: str) -> np.ndarray:
    """`_vector` for the fast tick: a float64 (n,) array passes with one sum (a non-finite entry
    makes it non-finite); anything else goes through `_vector`, which names what is wrong."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (n,) and math.isfinite(x.sum()):
        return x
    return _vector(x, n, what)


class CRPPolicy:
    """A trained CRP model ready for the control loop. Build with `CRPPolicy.load(path)`.

    Attributes: `layout` (observation layout name), `hand_name`, `spec`, `checkpoint`,
    `M`, `alpha`, `wrist_target` (policy layouts, see the module docstring).
    """

    def __init__(
        self,
        checkpoint: Checkpoint,
        spec: HandSpec,
        M: int = DEFAULT_M,
        alpha: float = DEFAULT_ALPHA,
        jit: bool = True,
        fast: bool = True,
    ) -> None:
        check_checkpoint(checkpoint, expect_hand=spec)
        self.checkpoint = checkpoint
        self.spec = spec
        self.layout = checkpoint.layout
        self.hand_name = checkpoint.hand
        self._lay = get_layout(checkpoint.layout)
        self.norm = Normalization.from_dict(checkpoint.normalization)
        mc = checkpoint.model_config
        n = spec.n_joints
        want = {"obs": self._lay.obs_dim(n), "action": self._lay.act_dim(n)}
        found = {"obs": mc.obs_dim, "action": mc.act_dim}
        stats = {"obs": self.norm.obs.lo.shape[0], "action": self.norm.action.lo.shape[0]}
        for key in want:
            if not want[key] == found[key] == stats[key]:
                raise PolicyError(
                    f"checkpoint {checkpoint.path}: layout {self.layout} for {n} joints needs {key} dim "
                    f"{want[key]}; model has {found[key]}, normalization has {stats[key]}"
                )
        self.n = n
        self.M, self.alpha = M, alpha
        self._agg = ChunkAggregator(mc.K, M, alpha)
        self.fast = fast
        self._net = _compile(checkpoint.build_model(), jit, rows=M if fast else None)
        self._window = np.zeros((mc.H, mc.obs_dim), dtype=np.float32)
        self._obs = torch.from_numpy(self._window).unsqueeze(0)  # shares memory with the window
        self._lower, self._upper = spec.lower_array, spec.upper_array
        # fast tick: x_n = x * obs_mul + obs_add and back as y * act_mul + act_add, the MinMax
        # maps multiplied out; the M newest predictions' first M rows, newest first
        obs, act = self.norm.obs, self.norm.action
        self._obs_mul, self._obs_add = 2.0 / obs.scale, -2.0 * obs.lo / obs.scale - 1.0
        self._act_mul, self._act_add = act.scale / 2.0, act.scale / 2.0 + act.lo
        self._relative = self.norm.relative
        self._from_command = self.norm.action_ref == "command"
        if self._from_command and not self._lay.command:
            raise PolicyError(
                f"checkpoint {checkpoint.path}: action_ref 'command' with layout {self.layout}, "
                "which does not observe the operator's command the offsets are from"
            )
        self._rows = np.zeros((M, M, mc.act_dim))  # denormalized: joint targets
        self._diag = np.arange(M)
        w = self._agg.weights
        self._mix = [w[:k] / w[:k].sum() for k in range(M + 1)]  # normalized weights of k predictions
        self.reset()

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        hand_spec: HandSpec | None = None,
        M: int = DEFAULT_M,
        alpha: float = DEFAULT_ALPHA,
        expect_layout: str | None = None,
        jit: bool = True,
        fast: bool = True,
    ) -> CRPPolicy:
        """Load a checkpoint. With `hand_spec` (or else the registry spec of the checkpoint's hand),
        a checkpoint for another hand or joint order raises CheckpointMismatchError.
        `fast=False` runs the reference tick (see the module docstring)."""
        ckpt = load_checkpoint(path, expect_hand=hand_spec, expect_layout=expect_layout)
        spec = hand_spec if hand_spec is not None else get_hand(ckpt.hand)
        return cls(ckpt, spec, M=M, alpha=alpha, jit=jit, fast=fast)

    def reset(self) -> None:
        """Forget the history, the previous operator command and the pending predictions."""
        self._fresh = True
        self._prev_cmd: np.ndarray | None = None
        self._agg.reset()
        self._n_rows = 0  # predictions in self._rows
        self.wrist_target: tuple[np.ndarray, np.ndarray] | None = None

    def _frame(self, state: HandState, q_cmd, goal, wrist, check=_vector) -> np.ndarray:
        """The un-normalized observation frame (D,); `check` validates and converts each input."""
        n, lay = self.n, self._lay
        kw = {"q": check(state.q, n, "state.q")}
        self._ref = kw["q"]  # a relative checkpoint's chunk is an offset from it (or from the command)
        if lay.current:
            kw["current"] = check(state.current, n, "state.current")
        if lay.intent:
            cmd = check(q_cmd, n, "q_cmd")
            kw["v_intent"] = np.zeros(n) if self._prev_cmd is None else cmd - self._prev_cmd
            kw["q_intent"] = cmd
            self._prev_cmd = cmd
            if self._from_command:
                self._ref = cmd
        if lay.observes_wrist:
            if wrist is None or len(wrist) != 2:
                raise PolicyError(f"layout {self.layout} needs wrist=(pos (3,), quat wxyz (4,))")
            kw["wrist_pos"] = check(wrist[0], 3, "wrist pos")
            kw["wrist_quat"] = check(wrist[1], 4, "wrist quat")
        if lay.policy:
            kw["goal"] = check(goal, 9, "goal")
        return observation_frame(lay, **kw)

    def __call__(
        self,
        state: HandState,
        q_cmd: np.ndarray | None = None,
        goal: np.ndarray | None = None,
        wrist: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray:
        """One control tick -> CRP (n,) rad, clamped to the joint limits. Raises PolicyError."""
        if not self.fast:
            return self._reference_tick(state, q_cmd, goal, wrist)
        frame = self._frame(state, q_cmd, goal, wrist, check=_fast_vector)
        frame = frame * self._obs_mul
        frame += self._obs_add
        w = self._window
        if self._fresh:
            w[:] = frame  # first-frame padding, as in training
            self._fresh = False
        else:
            w[:-1] = w[1:]
            w[-1] = frame
        with torch.inference_mode():
            # forward itself: the module call's Python wrapper costs ~10 us a tick
            rows = self._net.forward(self._obs).numpy()  # (M, A) float32, entries 0..M-1 of the new chunk
        if not math.isfinite(float(rows.sum())):
            raise PolicyError(f"checkpoint {self.checkpoint.path} predicted a non-finite CRP chunk")
        # aggregation: prediction m (m ticks old, newest first) contributes its entry m
        r = self._rows
        r[1:] = r[:-1]
        np.multiply(rows, self._act_mul, out=r[0])
        r[0] += self._act_add
        if self._relative:
            r[0, :, : self.n] += self._ref
        k = self._n_rows = min(self._n_rows + 1, self.M)
        d = self._diag[:k]
        action = self._mix[k] @ r[d, d]
        if self._lay.policy:
            self.wrist_target = (action[self.n : self.n + 3].copy(), rot6d_to_quat(action[self.n + 3 :]))
        return np.minimum(np.maximum(action[: self.n], self._lower), self._upper)

    def _reference_tick(self, state: HandState, q_cmd, goal, wrist) -> np.ndarray:
        """The tick spelled out: the whole chunk, `ChunkAggregator`, the `MinMax` maps."""
        frame = self.norm.obs.normalize(self._frame(state, q_cmd, goal, wrist))
        if self._fresh:
            self._window[:] = frame  # first-frame padding, as in training
            self._fresh = False
        else:
            self._window[:-1] = self._window[1:]
            self._window[-1] = frame
        with torch.inference_mode():
            chunk = self._net(self._obs)[0].numpy().astype(np.float64)
        if not np.all(np.isfinite(chunk)):
            raise PolicyError(f"checkpoint {self.checkpoint.path} predicted a non-finite CRP chunk")
        chunk = self.norm.action.denormalize(chunk)
        if self._relative:
            chunk[:, : self.n] += self._ref
        action = self._agg.push(chunk)
        if self._lay.policy:
            self.wrist_target = (action[self.n : self.n + 3].copy(), rot6d_to_quat(action[self.n + 3 :]))
        return np.clip(action[: self.n], self._lower, self._upper)
