"""The metrics of a studio take, so a take says what happened as a collected episode does.

`TakeTally` is fed every recorded frame on the loop thread (cheap: counts and maxima) and gives
the take's `metrics` attribute at Keep:

- measured on any hand (no ground truth needed): `duration_s`, `frames`, `mode_share`
  ({mode: share of frames}), `mode_switches` (changes of mode or checkpoint), `peak_current`
  (largest |current| of any joint, in `current_unit`) and `peak_current_joint`, `held_share`
  (share of frames whose target was held: E-stop, watchdog, a failed mode);
- in a sim scene, the scene's own `metrics()` after the last frame, the way `eval.rollout`
  stores a collected episode's (flat keys: `success`, `lift_height_m`, ...). They are simulation
  ground truth, which no real hand has, and cover the scene since its last reset (the studio
  resets it on start and with "Reset scene"), not only the take; `sim_ground_truth` lists them.

`success` is the operator's mark where they gave one (`success_source` "operator"), else the
scene's verdict (`success_source` "sim"), else absent; a sim take marked by its operator keeps the
scene's verdict as `sim_success`.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from crp.episode import Frame


class TakeTally:
    """Running tallies of one take. hz: control rate; joint_names: the hand's joints (n,)."""

    def __init__(self, hz: float, joint_names: tuple[str, ...], current_unit: str):
        self.hz = float(hz)
        self.joint_names = tuple(joint_names)
        self.current_unit = current_unit
        self.frames = 0
        self.modes: Counter = Counter()
        self.switches = 0
        self.held = 0
        self._last_assist: tuple[str, str] | None = None
        self._peak = -1.0
        self._peak_joint = ""
        self.scene_metrics: dict | None = None
        self.scene_error = ""

    def add(self, frame: Frame, held: str = "", scene=None) -> None:
        """One recorded frame; `held`: the tick's hold reason ("" when none); `scene`: the loop's
        scene, whose metrics are read now (the loop thread owns it)."""
        self.frames += 1
        if frame.assist is not None:
            self.modes[frame.assist[0]] += 1
            if self._last_assist is not None and frame.assist != self._last_assist:
                self.switches += 1
            self._last_assist = frame.assist
        self.held += bool(held)
        current = np.abs(frame.current)
        j = int(np.argmax(current))
        if current[j] > self._peak:
            self._peak, self._peak_joint = float(current[j]), self.joint_names[j]
        if scene is not None and not self.scene_error:
            try:
                self.scene_metrics = dict(scene.metrics())
            except Exception as exc:  # noqa: BLE001 - a scene's metrics bug must not stop the take
                self.scene_error = f"{type(exc).__name__}: {exc}"

    def metrics(self, success: bool | None = None) -> dict:
        """The take's metrics attribute (module docstring); `success`: the operator's mark or None."""
        n = max(self.frames, 1)
        out: dict = {
            "duration_s": self.frames / self.hz,
            "frames": self.frames,
            "mode_share": {m: c / n for m, c in sorted(self.modes.items())},
            "mode_switches": self.switches,
            "held_share": self.held / n,
            "current_unit": self.current_unit,
        }
        if self.frames:
            out.update(peak_current=self._peak, peak_current_joint=self._peak_joint)
        if self.scene_error:
            out["sim_metrics_error"] = self.scene_error
        sim = self.scene_metrics
        if sim is not None:
            taken = set(out) | ({"success"} if success is not None else set())  # the operator's mark wins
            sim = {(f"sim_{k}" if k in taken else k): v for k, v in sim.items()}
            out.update(sim)
            out["sim_ground_truth"] = sorted(sim)
        if success is not None:
            out.update(success=bool(success), success_source="operator")
        elif out.get("success") is not None:
            out["success_source"] = "sim"
        return out


__all__ = ["TakeTally"]
