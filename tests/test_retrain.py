"""The Retrain backend: which takes, `cat-studio train` in a background process, progress, cancel, the
offered checkpoint."""

from __future__ import annotations

import json
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from app.retrain import RetrainError, RetrainManager
from app.retrain_progress import Progress, error_lines, exit_text, format_duration, read_progress
from app.retrain_takes import TakeFilter, TakeFilterError, TakeIndex
from crp.episode import EpisodeMeta, write_episode
from hands.base import HandState
from hands.spec import get_hand
from teleop.assist import CRP_CURRENT, CRP_NO_CURRENT, RETARGETING, load_crp_assist

SPEC = get_hand("leap")
TINY = ("--feature-dim", "16", "--conv-channels", "16", "--d-model", "16", "--n-layers", "1")
TINY += ("--n-heads", "2", "--ff-dim", "32", "--latent-dim", "4", "--batch-size", "16")


def synthetic_episodes(folder: Path, n: int = 5, T: int = 40, metas: list[dict] | None = None) -> list[Path]:
    """Episodes of a hand closing towards random poses; current follows the tracking error.
    metas: per episode, more EpisodeMeta fields (metrics, tags, assist_table: then every frame
    runs the table's rows in turn, equal shares)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(SPEC.open_pose), np.asarray(SPEC.closed_pose)
    paths = []
    for i in range(n):
        s = np.clip(np.linspace(0, rng.uniform(0.5, 1.0), T), 0, 1)[:, None]
        q_cmd = lo + s * (hi - lo)
        q = np.vstack([q_cmd[:1], q_cmd[:-1]])
        wrist = np.tile([0.0, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0], (T, 1))
        arrays = {
            "time": np.arange(T) / SPEC.control_hz,
            "observations/qpos": q,
            "observations/qvel": np.gradient(q, axis=0) * SPEC.control_hz,
            "observations/current": 100 * (q_cmd - q) + rng.normal(0, 1, q.shape),
            "observations/wrist_pos": wrist[:, :3],
            "observations/wrist_quat": wrist[:, 3:],
            "action": q_cmd,
            "q_ref": q_cmd,
            "wrist_target": wrist,
        }
        extra = dict(metas[i]) if metas else {}
        table = extra.pop("assist_table", ())
        if table:
            arrays["assist"] = [table[k * len(table) // T] for k in range(T)]
        meta = EpisodeMeta.for_hand(SPEC, task="synthetic", seed=i, **extra)
        paths.append(write_episode(folder / f"ep_{i:02d}.h5", meta, arrays))
    return paths


def test_nothing_to_train_on_and_bad_mode_are_clear_errors(tmp_path):
    job = RetrainManager(SPEC, tmp_path)
    with pytest.raises(RetrainError, match="no kept episodes"):
        job.start([])
    with pytest.raises(RetrainError, match="no kept episodes"):
        job.start([tmp_path / "gone.h5"])  # deleted since it was kept
    with pytest.raises(RetrainError, match="retrain mode"):
        RetrainManager(SPEC, tmp_path, mode="Retargeting")
    assert not job.running and not job.finished and job.progress == 0.0


def test_layout_follows_the_mode(tmp_path):
    eps = [tmp_path / "a.h5"]
    with_cur = RetrainManager(SPEC, tmp_path, mode=CRP_CURRENT).command(eps, tmp_path / "run")
    without = RetrainManager(SPEC, tmp_path, mode=CRP_NO_CURRENT).command(eps, tmp_path / "run")
    assert with_cur[with_cur.index("--layout") + 1] == "teleop"
    assert without[without.index("--layout") + 1] == "teleop_no_current"
    assert str(eps[0]) in with_cur


def test_background_run_reports_progress_and_offers_a_loadable_checkpoint(tmp_path):
    episodes = synthetic_episodes(tmp_path / "eps")
    job = RetrainManager(SPEC, tmp_path / "retrain", epochs=3, extra_args=TINY)
    t0 = time.monotonic()
    run_dir = job.start(episodes)
    assert time.monotonic() - t0 < 5.0  # start does not wait for training
    with pytest.raises(RetrainError, match="already going"):
        job.start(episodes)
    seen = set()
    while job.running:
        assert time.monotonic() - t0 < 120, f"training did not finish: {(run_dir / 'train.log').read_text()}"
        seen.add(job.progress)
        time.sleep(0.2)
    message = job.message
    assert job.checkpoint == run_dir / "best.pt", message
    assert message.startswith("done:") and job.progress == 1.0
    assert all(0.0 <= p <= 1.0 for p in seen)
    assist = load_crp_assist(job.checkpoint, CRP_CURRENT, SPEC)  # a CRP w/ current checkpoint
    n = SPEC.n_joints
    out = assist(HandState(0.0, np.zeros(n), np.zeros(n), np.zeros(n)), np.zeros(n))
    assert out.shape == (n,) and np.all(np.isfinite(out))


def test_an_invalid_kept_episode_is_refused_before_a_run_starts(tmp_path):
    good = synthetic_episodes(tmp_path / "eps", n=2)
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not an episode")
    job = RetrainManager(SPEC, tmp_path / "retrain", epochs=1, extra_args=TINY)
    with pytest.raises(RetrainError, match=r"1 of 3 kept episodes are invalid.*bad\.h5: not a readable HDF5"):
        job.start([*good, bad])
    assert job.proc is None and not (tmp_path / "retrain").exists()


def test_failed_run_says_why(tmp_path):
    episodes = synthetic_episodes(tmp_path / "eps", n=2)
    job = RetrainManager(SPEC, tmp_path / "retrain", epochs=0, extra_args=TINY)  # train refuses --epochs 0
    job.start(episodes)
    t0 = time.monotonic()
    while job.running:
        assert time.monotonic() - t0 < 60
        time.sleep(0.2)
    message = job.message
    assert message.startswith("training failed (exit 2)") and job.checkpoint is None
    assert "--epochs 0: expected a value >= 1" in message


# --- which takes: the filter ---------------------------------------------------------------------
TAKES = [
    dict(metrics={"success": True}, tags=("slip",)),  # 0: success, Retargeting
    dict(metrics={"success": False}),  # 1: failure, Retargeting
    dict(assist_table=((RETARGETING, ""), (CRP_CURRENT, "a.pt"))),  # 2: unmarked, switched to CRP
    dict(assist_mode=CRP_CURRENT, tags=("retry", "slip")),  # 3: unmarked, CRP all along (no /assist)
]


def test_the_filter_selects_by_outcome_mode_and_tag(tmp_path):
    paths = synthetic_episodes(tmp_path / "eps", n=4, metas=TAKES)
    bad = tmp_path / "eps" / "bad.h5"
    bad.write_bytes(b"not an episode")
    index = TakeIndex(SPEC.name)
    infos = [index.info(p) for p in paths]
    assert [i.outcome for i in infos] == ["success", "failure", "unmarked", "unmarked"]
    assert infos[2].modes == {RETARGETING, CRP_CURRENT} and infos[3].modes == {CRP_CURRENT}

    def chosen(**kw) -> list[int]:
        sel = index.select([*paths, bad, tmp_path / "gone.h5"], TakeFilter(**kw))
        assert sel.total == 5 and [t.path for t in sel.unreadable] == [bad]  # a deleted take: not counted
        return [paths.index(p) for p in sel.selected]

    assert chosen() == [0, 1, 2, 3]  # the defaults keep every readable take
    assert chosen(outcomes={"success", "unmarked"}) == [0, 2, 3]
    assert chosen(modes={RETARGETING}) == [0, 1]  # take 2 also ran CRP: left out
    assert chosen(modes={RETARGETING, CRP_CURRENT}, outcomes={"unmarked"}) == [2, 3]
    assert chosen(with_tags=("slip",)) == [0, 3]
    assert chosen(with_tags=("slip", "retry"), without_tags=("retry",)) == [0]
    assert chosen(outcomes=()) == []
    sel = index.select([*paths, bad], TakeFilter(outcomes={"failure"}))
    assert sel.summary() == "1 of 5 kept takes selected (1 unreadable: bad.h5)"
    flt = TakeFilter.from_text(["success"], [RETARGETING], " slip, retry ", "")
    assert flt.with_tags == ("slip", "retry") and flt.without_tags == ()
    assert flt.describe() == "outcome success · modes Retargeting · with a tag of slip, retry"
    with pytest.raises(TakeFilterError, match=r"unknown outcomes \['won'\]; valid: \['success'"):
        TakeFilter(outcomes={"won"})
    with pytest.raises(TakeFilterError, match="unknown modes"):
        TakeFilter(modes={"Autopilot"})
    with pytest.raises(TakeFilterError, match="take filter: .*tag"):
        TakeFilter.from_text(["success"], [RETARGETING], "x" * 1000)


def test_a_filter_that_selects_nothing_is_refused_before_a_run_starts(tmp_path):
    paths = synthetic_episodes(tmp_path / "eps", n=4, metas=TAKES)
    job = RetrainManager(SPEC, tmp_path / "retrain", epochs=1, extra_args=TINY)
    flt = TakeFilter(outcomes={"failure"}, modes={CRP_CURRENT})
    with pytest.raises(RetrainError, match=r"the filter selects none of the 4 kept takes \(outcome failure"):
        job.start(paths, flt)
    assert job.proc is None and not (tmp_path / "retrain").exists()
    status = job.poll()
    assert status.state == "idle" and status.message.startswith("not started: the filter selects none")


# --- what a run reports: losses, ETA, errors -----------------------------------------------------
def test_progress_reads_losses_epoch_and_eta_from_the_run_files(tmp_path):
    assert read_progress(tmp_path, 10) == Progress(10, 0, (), (), 0.0, None, started=False)
    (tmp_path / "progress.json").write_text(
        json.dumps({"epoch": 0, "samples": 25, "of": 100, "epoch_s": 20.0})
    )
    p = read_progress(tmp_path, 10)  # a quarter of the first epoch in 20 s: 80 s an epoch
    assert p.started and p.fraction == pytest.approx(0.025) and p.eta_s == pytest.approx(9.75 * 80)
    assert p.line() == "epoch 1/10 · ETA 13 min 00 s"
    rows = [{"epoch": e, "train_ref": 1.0 / (e + 1), "eval_ref": [0.5, 0.3, 0.4][e], "seconds": s}
            for e, s in enumerate([100.0, 60.0, 80.0])]  # fmt: skip
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "progress.json").write_text(
        json.dumps({"epoch": 3, "samples": 50, "of": 100, "epoch_s": 9.0})
    )
    p = read_progress(tmp_path, 10)
    assert (p.done, p.train_loss, p.eval_loss, p.best) == (3, (1.0, 0.5, 1 / 3), (0.5, 0.3, 0.4), (2, 0.3))
    assert p.fraction == pytest.approx(0.35) and p.eta_s == pytest.approx(6.5 * 80)  # mean of the last 3
    assert p.line() == "epoch 4/10 · train 0.3333 · held-out 0.4 · ETA 8 min 40 s"
    assert format_duration(3 * 3600 + 125) == "3 h 02 min" and format_duration(-1) == "0 s"


def test_error_lines_say_what_went_wrong():
    tb = 'loading\nTraceback (most recent call last):\n  File "x.py", line 3, in f\n    g()\n'
    tb += '  File "crp/data.py", line 9, in g\n    raise ValueError\nValueError: no frames in ep_01.h5\n'
    assert error_lines(tb) == ['File "crp/data.py", line 9, in g', "ValueError: no frames in ep_01.h5"]
    assert error_lines("a\n\nb\ncat-studio train: the eval split is empty\n") == [
        "a",
        "b",
        "cat-studio train: the eval split is empty",
    ]
    assert exit_text(1) == "exit 1" and exit_text(-15) == "exit -15: stopped by SIGTERM"
    assert exit_text(-9) == "exit -9: stopped by SIGKILL (out of memory?)"


def wait_for(job, cond, timeout: float, what: str):
    t0 = time.monotonic()
    while True:
        status = job.poll()
        if cond(status):
            return status
        log = (job.run_dir / "train.log").read_text() if job.run_dir else ""
        assert time.monotonic() - t0 < timeout, f"timed out waiting for {what}: {status}\n{log}"
        time.sleep(0.1)


def test_cancel_stops_the_run_and_offers_its_best_checkpoint(tmp_path):
    paths = synthetic_episodes(tmp_path / "eps", n=6, metas=[*TAKES, {}, {}])
    job = RetrainManager(SPEC, tmp_path / "retrain", epochs=5000, extra_args=TINY)
    run_dir = job.start(paths, TakeFilter(outcomes={"success", "unmarked"}))
    assert [a for a in job.proc.args if a.endswith(".h5")] == [str(paths[i]) for i in (0, 2, 3, 4, 5)]
    status = wait_for(job, lambda s: s.progress is not None and s.progress.done >= 3, 120, "3 epochs")
    assert status.state == "running" and status.offer is None  # offered once the run has ended
    assert re.fullmatch(
        r"training on 5 takes · epoch \d+/5000 · train \S+ · held-out \S+ · ETA .+", status.message
    )
    assert status.progress.eta_s > 0 and len(status.progress.eval_loss) == status.progress.done
    job.cancel()
    assert job.poll().state in ("cancelling", "cancelled")  # cancel returns at once
    status = wait_for(job, lambda s: not s.active, 30, "the run to stop")
    assert status.state == "cancelled" and job.proc.poll() is not None
    done = status.progress.done
    offer = status.offer
    assert status.message == (
        f"cancelled after {done} of 5000 epochs; the best checkpoint so far is offered: epoch {offer.epoch}, "
        f"held-out loss {offer.eval_ref:.4g}"
    )
    assert offer.path == run_dir / "best.pt" and 1 <= offer.epoch <= done
    assert offer.eval_ref == pytest.approx(status.progress.eval_loss[offer.epoch - 1])
    assert re.fullmatch(rf"Use checkpoint from epoch {offer.epoch} \(held-out loss [\d.e-]+\)", offer.label)
    assert not list(run_dir.glob("*.tmp"))
    load_crp_assist(offer.path, CRP_CURRENT, SPEC)
    assert job.start(paths, TakeFilter(outcomes={"success", "failure"})) != run_dir  # a new run may start
    job.close()  # the studio's exit: stops it and waits
    assert job.poll().state == "cancelled" and job.proc.poll() is not None


def test_a_run_killed_from_outside_says_so_and_still_offers_its_best(tmp_path):
    paths = synthetic_episodes(tmp_path / "eps", n=5)
    job = RetrainManager(SPEC, tmp_path / "retrain", epochs=5000, extra_args=TINY)
    run_dir = job.start(paths)
    # an epoch reported and its best checkpoint on disk (the progress line comes before the save)
    wait_for(
        job,
        lambda s: s.progress is not None and s.progress.done >= 1 and (run_dir / "best.pt").exists(),
        120,
        "an epoch and its best.pt",
    )
    job.proc.send_signal(signal.SIGTERM)  # not our Cancel: someone else ended it
    status = wait_for(job, lambda s: not s.active, 30, "the run to end")
    assert status.state == "failed" and status.offer is not None
    assert status.message.startswith("training failed (exit -15: stopped by SIGTERM) after ")
    assert f"; the best checkpoint so far is offered: epoch {status.offer.epoch}, " in status.message


def test_a_failed_run_shows_the_training_process_error(tmp_path):
    paths = synthetic_episodes(tmp_path / "eps", n=1)  # no held-out split to be had from one take
    job = RetrainManager(SPEC, tmp_path / "retrain", epochs=3, extra_args=TINY)
    job.start(paths)
    status = wait_for(job, lambda s: not s.active, 60, "the run to fail")
    assert status.state == "failed" and status.offer is None
    assert status.message == (
        "training failed (exit 1) after 0 of 3 epochs: cat-studio train: an eval split needs at least "
        "2 episodes, found 1; no checkpoint was saved"
    )
