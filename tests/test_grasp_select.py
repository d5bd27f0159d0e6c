"""`cat-studio select`: teleop grasp checkpoints ranked by closed-loop rollouts (eval/grasp_select.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from app.cli import main as cli
from crp.checkpoint import untrained_checkpoint
from eval import grasp_checks
from eval.grasp_select import SELECT_SEED_BASE, pick
from hands.spec import get_hand

SHIPPED = Path(__file__).resolve().parents[1] / "crp" / "checkpoints"
WRIST = SHIPPED / "leap_grasp_teleop_wrist.pt"
WRIST_NC = SHIPPED / "leap_grasp_teleop_wrist_no_current.pt"


def _row(name, held, drift, lead, follow=0.7):
    return {
        "checkpoint": name,
        "held": held,
        "drift_rad": drift,
        "lead_closure": lead,
        "follow_closure": follow,
    }


def test_pick_drift_first_then_held_then_lead():
    rows = [_row("a", 9, 0.5, 0.0), _row("b", 5, 0.05, 0.06), _row("c", 5, 0.08, 0.01)]
    rows.append(_row("d", 4, 0.0, 0.0))
    chosen, eligible = pick(rows, drift_max=0.1)
    assert (chosen["checkpoint"], eligible) == ("c", True)  # a drifts; b and c hold 5, c leads less
    chosen, eligible = pick([_row("a", 2, 0.5, None), _row("b", 3, 0.9, 0.2)], drift_max=0.1)
    assert (chosen["checkpoint"], eligible) == ("b", False)  # none eligible: the most held, flagged
    chosen, _ = pick([_row("a", 3, 0.0, None), _row("b", 3, 0.0, 0.3)], drift_max=0.1)
    assert chosen["checkpoint"] == "b"  # no contact measured ranks after any measured lead
    # one that holds still but no longer follows a slow drag is not eligible either
    rows = [_row("still", 9, 0.0, 0.0, follow=0.3), _row("follows", 4, 0.05, 0.0, follow=0.62)]
    assert pick(rows, drift_max=0.1)[0]["checkpoint"] == "follows"
    assert pick(rows, drift_max=0.1, follow_tol=0.5)[0]["checkpoint"] == "still"


def test_refuses_a_mix_of_modes_and_a_missing_file_naming_them(tmp_path, capsys):
    assert cli(["select", str(WRIST), str(WRIST_NC), "--out", str(tmp_path / "x.pt")]) == 1
    err = capsys.readouterr().err
    assert "different modes" in err and WRIST.name in err and WRIST_NC.name in err
    assert not (tmp_path / "x.pt").exists()
    assert cli(["select", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "x.pt")]) == 2
    assert "nope.pt" in capsys.readouterr().err


def test_idle_drift_is_zero_for_retargeting_and_large_for_an_untrained_model(tmp_path):
    from eval.grasp_select import load_candidate

    assert grasp_checks.idle_drift(None, seconds=1.0) == (0.0, 0.0)
    path = untrained_checkpoint(tmp_path / "u.pt", get_hand("leap"), layout="teleop_wrist")
    assist, _ = load_candidate(path)
    drift, drift_3s = grasp_checks.idle_drift(assist, seconds=1.0)
    assert drift == drift_3s and drift > 0.1  # random weights pull the fingers off the command


def test_free_follow_ends_at_the_slider_under_retargeting_and_not_under_an_untrained_model(tmp_path):
    from eval.grasp_select import load_candidate
    from teleop.assist import RETARGETING

    for to in (0.3, grasp_checks.FOLLOW_TO):
        assert abs(grasp_checks.free_follow(RETARGETING, to=to) - to) < 0.05
    # random weights put the fingers somewhere of their own: not where a drag to 0.3 ends
    path = untrained_checkpoint(tmp_path / "u.pt", get_hand("leap"), layout="teleop_wrist")
    assist, mode = load_candidate(path)
    assert abs(grasp_checks.free_follow(mode, assist, to=0.3) - 0.3) > grasp_checks.FOLLOW_TOL


def test_select_rolls_out_each_candidate_and_keeps_the_one_that_holds(tmp_path, capsys):
    untrained = untrained_checkpoint(tmp_path / "untrained.pt", get_hand("leap"), layout="teleop_wrist")
    out = tmp_path / "chosen" / "best.pt"
    args = ["select", str(untrained), str(WRIST), "--seeds", "1", "--other-seeds", "0", "--out", str(out)]
    args += ["--drift-max", "3.0", "--follow-tol", "1.0"]  # both eligible: the choice is by episodes held
    assert cli(args) == 0
    record = json.loads(out.with_name("best.pt.selection.json").read_text())
    rows = {r["checkpoint"]: r for r in record["candidates"]}
    assert set(rows) == {str(untrained), str(WRIST)} and record["seeds"] == [SELECT_SEED_BASE]
    assert rows[str(WRIST)]["held"] > rows[str(untrained)]["held"]
    assert record["selected"] == str(WRIST) and out.read_bytes() == WRIST.read_bytes()
    for row in rows.values():
        assert row["episodes"] == 3 and 0 <= row["held"] <= 3  # foam cup: novice, skilled, slider path
        assert np.isfinite(row["drift_rad"]) and row["mode"] == "CRP w/ current"
        assert np.isfinite(row["follow_closure"])
    assert "selected" in capsys.readouterr().out


def test_slider_path_crushes_the_cup_under_retargeting():
    from teleop.assist import RETARGETING

    deformed, lifted = grasp_checks.slider_episode(RETARGETING, seed=0)
    assert deformed and lifted  # bench_foam's slider_deformed_retarget = 1.0: no regard for the cup
