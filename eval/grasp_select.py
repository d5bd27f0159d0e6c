"""`cat-studio select`: choose a teleop grasp checkpoint by closed-loop outcomes, not held-out loss.

Why: the held-out chunk loss of a LEAP grasp run barely moves between saved epochs while the grip
they give swings from "barely closes" to "crushes half the cups", and two training runs of one
recipe differ as much (crp/checkpoints/README.md). So each candidate (saved epochs, averaged
files, other runs) is rolled out, as the issue "The foam cup survives" asks, on validation seeds
that no demo (1_000_000..) and no reported trial (0.., 100..) uses:

- idle drift: the command held still for 10 s in free space (eval.grasp_checks.idle_drift);
- free follow: a slow grasp-slider drag to 0.7 in free space (eval.grasp_checks.free_follow): the
  closure the hand ends at (holding still must not stop the model following slow intent);
- the foam cup under the scripted novice and skilled operator (`--seeds` each) and on the
  studio's slider path (`--seeds`), with the CRP's lead over the operator at contact;
- the other objects under the novice (`--other-seeds` each): the model must still carry them.

Rule: a candidate drifting more than `--drift-max` rad, or ending the free-space drag more than
`--follow-tol` closure units from 0.7, is not eligible; among the eligible the
most episodes held (lifted and not deformed) wins; ties: the smaller lead at contact, then the
name. If none is eligible the command says so and chooses among all (selection.json records
it). The mode (CRP w/ or w/o current) follows each checkpoint's layout; every candidate must be
for the same hand and the same mode. Writes the choice to `--out` and every candidate's figures
to `<out>.selection.json`.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from eval.grasp_checks import FOLLOW_TO, FOLLOW_TOL
from hands.errors import CatStudioError

SELECT_SEED_BASE = 3_500_000
FOAM = "foam_cup"
OPERATORS = ("novice", "skilled")


class GraspSelectError(CatStudioError):
    """The candidates cannot be compared (another hand or mode, a failed rollout)."""


@dataclass(frozen=True)
class Config:
    """Roll out teleop grasp checkpoints on validation seeds and keep the one that grips best."""

    checkpoints: Annotated[tuple[Path, ...], tyro.conf.Positional]
    """candidate checkpoints (e.g. runs/tw/epoch_*.pt and averaged files), layout teleop_wrist*"""
    out: Path = Path("selected.pt")
    """where to copy the chosen checkpoint; its figures go to OUT.selection.json"""
    seeds: int = 8
    """validation seeds per foam-cup condition (novice, skilled, slider path)"""
    other_seeds: int = 2
    """validation seeds per other object (novice); 0 leaves them out"""
    drift_max: float = 0.1
    """rad: the largest idle drift an eligible candidate may show"""
    follow_tol: float = FOLLOW_TOL
    """closure units: how far from 0.7 an eligible candidate may end the free-space drag"""

    def validate(self) -> None:
        from hands.argcheck import fail, in_range

        if not self.checkpoints:
            raise fail(self, "checkpoints", "one or more checkpoint files", name="CHECKPOINTS")
        missing = [str(p) for p in self.checkpoints if not p.is_file()]
        if missing:
            raise fail(
                self, "checkpoints", f"existing files (missing: {', '.join(missing)})", name="CHECKPOINTS"
            )
        if self.out.resolve() in {p.resolve() for p in self.checkpoints}:
            raise fail(self, "out", "a file that is not one of the candidates")
        in_range(self, "seeds", 1, 1000)
        in_range(self, "other_seeds", 0, 1000)
        in_range(self, "drift_max", 0.0, 10.0)
        in_range(self, "follow_tol", 0.0, 1.0)


def validation_seeds(n: int) -> list[int]:
    return [SELECT_SEED_BASE + i for i in range(n)]


def load_candidate(path: Path, spec=None):
    """(assist, mode) of a checkpoint: CRP w/ current if its layout observes current, else w/o."""
    from crp.data import get_layout
    from crp.policy import CRPPolicy
    from hands.spec import get_hand
    from teleop.assist import CRP_CURRENT, CRP_NO_CURRENT, CRPAssist

    policy = CRPPolicy.load(path, hand_spec=spec or get_hand("leap"))
    layout = get_layout(policy.layout)
    if not layout.observes_wrist:
        raise GraspSelectError(
            f"checkpoint {path}: layout {policy.layout!r} does not observe the wrist; the grasp scene's "
            "hand is on an arm, so select among teleop_wrist or teleop_wrist_no_current checkpoints"
        )
    mode = CRP_CURRENT if layout.current else CRP_NO_CURRENT
    return CRPAssist(policy, name=mode, checkpoint=str(path)), mode


def assess(
    path: Path, assist, mode: str, seeds: list[int], other_seeds: list[int], objects: list[str]
) -> dict:
    """One candidate's closed-loop figures (module docstring); `assist, mode` from `load_candidate`.
    Only the foam-cup episodes are recorded (the lead at contact is read from the recording)."""
    from crp.recorder import Recorder
    from eval import grasp_checks
    from eval.rollout import run_episode
    from scenes import make_operator, make_scene

    row: dict = {"checkpoint": str(path), "mode": mode}
    row["drift_rad"], row["drift_3s_rad"] = grasp_checks.idle_drift(assist)
    row["follow_closure"] = grasp_checks.free_follow(mode, assist)
    held = episodes = 0
    leads: list[float] = []
    conditions = [(FOAM, op, seeds) for op in OPERATORS] + [(o, "novice", other_seeds) for o in objects]
    with tempfile.TemporaryDirectory() as tmp:
        for obj, op, obj_seeds in conditions:
            if not obj_seeds:
                continue
            scene = make_scene("grasp", object=obj)
            operator = make_operator(op, scene)
            n_held = n_deformed = 0
            with Recorder(Path(tmp) / f"{obj}_{op}") if obj == FOAM else contextlib.nullcontext() as rec:
                for seed in obj_seeds:
                    res = run_episode(
                        scene,
                        operator,
                        assist,
                        recorder=rec,
                        seed=seed,
                        name=f"s{seed}",
                    )
                    if rec is not None:
                        rec.wait()
                        lead = grasp_checks.contact_lead(Path(res["path"]))
                        if lead is not None:
                            leads.append(lead)
                    deformed = bool(res["metrics"]["deformed"])
                    n_deformed += deformed
                    n_held += bool(res["metrics"]["success"]) and not deformed
            row[f"{obj}_{op}_held"] = n_held
            row[f"{obj}_{op}_deformed"] = n_deformed
            held += n_held
            episodes += len(obj_seeds)
    slider = [grasp_checks.slider_episode(mode, s, assist=assist) for s in seeds]
    row["slider_held"] = sum(lifted and not deformed for deformed, lifted in slider)
    row["slider_deformed"] = sum(deformed for deformed, _ in slider)
    row["held"] = held + row["slider_held"]
    row["episodes"] = episodes + len(seeds)
    row["lead_closure"] = float(np.median(leads)) if leads else None
    return row


def eligible_row(row: dict, drift_max: float, follow_tol: float) -> bool:
    """Holds still at zero intent and follows a slow drag in free space (module docstring)."""
    return row["drift_rad"] <= drift_max and abs(row["follow_closure"] - FOLLOW_TO) <= follow_tol


def pick(rows: list[dict], drift_max: float, follow_tol: float = FOLLOW_TOL) -> tuple[dict, bool]:
    """(the chosen row, whether any candidate was eligible): module docstring's rule."""
    if not rows:
        raise GraspSelectError("no candidates to select from")
    eligible = [r for r in rows if eligible_row(r, drift_max, follow_tol)]
    pool = eligible or rows
    lead = lambda r: r["lead_closure"] if r["lead_closure"] is not None else float("inf")  # noqa: E731
    return min(pool, key=lambda r: (-r["held"], lead(r), r["checkpoint"])), bool(eligible)


def select(
    paths,
    out: Path,
    seeds: int,
    other_seeds: int,
    drift_max: float,
    follow_tol: float = FOLLOW_TOL,
    log=print,
) -> dict:
    """Assess every candidate, copy the chosen one to `out`, write `<out>.selection.json`."""
    from scenes.objects import OBJECTS

    val = validation_seeds(max(seeds, other_seeds))
    objects = [o for o in OBJECTS if o != FOAM]
    loaded = [(Path(p), *load_candidate(Path(p))) for p in paths]  # refuse a mix before any rollout
    if len({mode for _, _, mode in loaded}) > 1:
        listing = ", ".join(f"{p}: {m}" for p, _, m in loaded)
        raise GraspSelectError(
            f"the candidates are for different modes ({listing}); compare checkpoints of one mode"
        )
    rows = []
    for path, assist, mode in loaded:
        row = assess(path, assist, mode, val[:seeds], val[:other_seeds], objects)
        log(
            f"{path}: held {row['held']}/{row['episodes']}, drift {row['drift_rad']:.3f} rad, "
            f"free follow {row['follow_closure']:.2f}, "
            f"lead {row['lead_closure'] if row['lead_closure'] is None else round(row['lead_closure'], 3)}, "
            f"foam deformed {row['foam_cup_novice_deformed']}+{row['foam_cup_skilled_deformed']}"
            f"+{row['slider_deformed']} of {3 * seeds}"
        )
        rows.append(row)
    chosen, eligible = pick(rows, drift_max, follow_tol)
    record = {
        "rule": f"idle drift <= {drift_max} rad and free follow within {follow_tol} of 0.7; "
        "then most episodes held (lifted, not deformed); "
        "ties: smaller lead at contact, then name",
        "eligible_any": eligible,
        "seeds": val[:seeds],
        "other_seeds": val[:other_seeds],
        "candidates": rows,
        "selected": chosen["checkpoint"],
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(chosen["checkpoint"], out)
    Path(f"{out}.selection.json").write_text(json.dumps(record, indent=1))
    return record


def main(cfg: Config) -> int:
    import torch

    torch.set_num_threads(1)
    record = select(cfg.checkpoints, cfg.out, cfg.seeds, cfg.other_seeds, cfg.drift_max, cfg.follow_tol)
    if not record["eligible_any"]:
        print(
            f"select: WARNING no candidate holds still at zero intent (drift <= {cfg.drift_max} rad) "
            f"and follows a slow drag (within {cfg.follow_tol} of 0.7); "
            "chose the one holding the most episodes among all",
            file=sys.stderr,
        )
    print(f"selected {record['selected']} -> {cfg.out} (figures: {cfg.out}.selection.json)")
    return 0
