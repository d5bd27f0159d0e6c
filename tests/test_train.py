"""crp.train: KL schedule, overfitting, checkpoints/resume, torchrun DDP, and current vs no current.

The synthetic contact episodes stand in for sim data until the lead adds a
version on real sim episodes: a finger closes onto an object of random size
and stiffness; the object is a spring, so the joint barely moves after
contact while the PD error, i.e. the current, grows. The demonstrator
presses to a depth of 0.4 / stiffness past the contact point. Once it holds,
q and the intent velocity (0) look alike for every object and for a free
hold, so only the current tells how far the command sits past q.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from crp.checkpoint import load_checkpoint
from crp.data import Dataset, Samples, build_dataset
from crp.episode import EpisodeMeta, write_episode
from crp.errors import TrainError
from crp.train import PRESETS, Config, kl_weight_at, layout_observes_current, lr_at, train
from hands.spec import get_hand

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
HAND = get_hand("dex3_left")
KP = 1.0  # synthetic PD gain: current = KP * (q_cmd - q) per joint

# A tiny model: the properties tested here do not depend on its size.
TINY = dict(
    feature_dim=32, conv_channels=32, d_model=32, n_layers=1, n_heads=2, ff_dim=64, latent_dim=8, dropout=0.0
)


def contact_episode(rng: np.random.Generator, T: int = 60) -> dict[str, np.ndarray]:
    """One synthetic grasp (arrays keyed as crp.episode expects) plus `contact` (T,) bool."""
    direction = np.sign(np.asarray(HAND.closed_pose))  # closing direction per joint (0: thumb_0 stays)
    touches = rng.random() < 0.75
    s_contact = rng.uniform(0.2, 0.6)
    k = rng.uniform(1.0, 5.0)
    target = s_contact + 0.4 / k if touches else rng.uniform(0.3, 0.9)
    start = rng.integers(0, 6)
    s_cmd = np.clip(0.04 * (np.arange(T) - start), 0.0, None)
    s_cmd = np.minimum(s_cmd, target)
    s = np.zeros(T)
    for t in range(1, T):
        eq = s_cmd[t]
        if touches and s_cmd[t] > s_contact:  # spring object: kp (cmd - s) = k (s - s_contact)
            eq = (KP * s_cmd[t] + k * s_contact) / (KP + k)
        s[t] = s[t - 1] + 0.5 * (eq - s[t - 1])
    q = s[:, None] * direction
    q_cmd = s_cmd[:, None] * direction
    current = KP * (q_cmd - q) + rng.normal(0.0, 0.004, q.shape)
    wrist = np.tile([0.0, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0], (T, 1))
    return {
        "time": np.arange(T) / HAND.control_hz,
        "observations/qpos": q,
        "observations/qvel": np.gradient(q, axis=0) * HAND.control_hz,
        "observations/current": current,
        "observations/wrist_pos": wrist[:, :3],
        "observations/wrist_quat": wrist[:, 3:],
        "action": q_cmd,
        "q_ref": q_cmd,
        "wrist_target": wrist,
        "contact": touches & (s_cmd > s_contact),
    }


def write_contact_episodes(folder: Path, n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Write n episodes into folder; returns {file path: contact mask (T,)}."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    masks = {}
    for i in range(n):
        arrays = contact_episode(rng)
        contact = arrays.pop("contact")
        path = write_episode(
            folder / f"ep_{i:03d}.h5", EpisodeMeta.for_hand(HAND, task="synthetic", seed=i), arrays
        )
        masks[str(Path(path).resolve())] = contact
    return masks


@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> tuple[Path, dict]:
    folder = tmp_path_factory.mktemp("contact")
    return folder, write_contact_episodes(folder, 30, seed=0)


def tiny_cfg(out: Path, data: Path | None = None, **kw) -> Config:
    base = dict(
        data=(data,) if data else (),
        out=out,
        epochs=4,
        lr=3e-3,
        batch_size=32,
        kl_anneal_epochs=2,
        progress=False,
        seed=0,
        device="cpu",
        **TINY,
    )
    base.update(kw)
    return Config(**base)


def test_kl_schedule_values():
    assert kl_weight_at(0, 1e-5, 100) == pytest.approx(1e-7)
    assert kl_weight_at(49, 1e-5, 100) == pytest.approx(5e-6)
    assert kl_weight_at(99, 1e-5, 100) == pytest.approx(1e-5)
    assert kl_weight_at(250, 1e-5, 100) == pytest.approx(1e-5)
    assert kl_weight_at(3, 0.0, 100) == 0.0
    assert kl_weight_at(0, 2.0, 1) == 2.0
    with pytest.raises(TrainError, match="kl_anneal_epochs"):
        kl_weight_at(0, 1e-5, 0)
    with pytest.raises(TrainError, match="kl_weight"):
        kl_weight_at(0, -1.0, 10)


def test_lr_schedule_values():
    assert lr_at(0.0, 1e-3, "constant", 0.05) == lr_at(1.0, 1e-3, "constant", 0.05) == 1e-3
    assert lr_at(0.0, 1e-3, "cosine", 0.05) == pytest.approx(1e-3)
    assert lr_at(0.5, 1e-3, "cosine", 0.05) == pytest.approx(1e-3 * (0.05 + 0.95 * 0.5))
    assert lr_at(1.0, 1e-3, "cosine", 0.05) == pytest.approx(5e-5)
    assert lr_at(1.0, 1e-3, "cosine", 0.0) == pytest.approx(0.0, abs=1e-18)
    with pytest.raises(TrainError, match="unknown lr schedule 'step'"):
        lr_at(0.5, 1e-3, "step", 0.05)


def test_a_cosine_run_ends_at_the_minimum_lr(episodes, tmp_path):
    folder, _ = episodes
    ds = build_dataset([folder], "teleop")
    cosine = train(tiny_cfg(tmp_path / "cos", lr_schedule="cosine", lr_min_ratio=0.1), dataset=ds)
    ends = [r["lr_end"] for r in cosine.history]
    assert all(a > b for a, b in zip(ends, ends[1:])) and ends[-1] == pytest.approx(3e-4)  # 0.1 x 3e-3
    assert all(r["lr"] == 3e-3 for r in cosine.history)  # the base lr, as before
    const = train(tiny_cfg(tmp_path / "const"), dataset=ds)
    assert [r["lr_end"] for r in const.history] == [3e-3] * 4
    # the first step is at the base lr either way; the runs part after it
    assert const.history[-1]["train_loss"] != pytest.approx(cosine.history[-1]["train_loss"], rel=1e-3)


def test_presets_follow_the_paper_table():
    paper = Config(preset="paper").hyper()
    assert (paper.epochs, paper.lr, paper.batch_size, paper.kl_anneal_epochs) == (300, 1e-4, 32, 100)
    quick = Config(preset="quick", epochs=7, lr=1e-3).hyper()
    assert (quick.epochs, quick.lr, quick.batch_size) == (7, 1e-3, PRESETS["quick"].batch_size)
    assert paper.kl_weight == 1e-5 and quick.kl_weight == 1.0  # quick: see crp/checkpoints/README.md
    assert Config(preset="paper", kl_weight=0.0).hyper().kl_weight == 0.0  # explicit beats the preset


def test_layouts_with_current_train_the_current_head():
    assert layout_observes_current("teleop") and layout_observes_current("policy")
    assert not layout_observes_current("teleop_no_current")
    with pytest.raises(TrainError, match="teleop_no_current"):
        layout_observes_current("bogus")


def test_tiny_dataset_overfits_and_writes_run_files(episodes, tmp_path):
    folder, _ = episodes
    # kl_weight 1 keeps the training posterior from carrying the answer (see the current test).
    cfg = tiny_cfg(tmp_path / "run", folder, epochs=8, checkpoint_every=2, keep_checkpoints=0, kl_weight=1.0)
    result = train(cfg)
    first, last = result.initial_eval["eval_ref"], min(r["eval_ref"] for r in result.history)
    assert last < first / 10, f"held-out loss fell only from {first:.4f} to {last:.4f}"
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == list(range(8))
    assert [r["kl_weight"] for r in rows[:3]] == pytest.approx([0.5, 1.0, 1.0])  # annealed over 2 epochs
    assert all(r["train_cur"] is not None for r in rows)  # teleop observes current
    periodic = sorted(p.name for p in (tmp_path / "run").glob("epoch_*.pt"))
    assert periodic == [f"epoch_{e:04d}.pt" for e in range(2, 9, 2)]
    best = load_checkpoint(result.best_path, expect_hand=HAND, expect_layout="teleop")
    best_row = min(rows, key=lambda r: r["eval_ref"])
    assert best.epoch == best_row["epoch"]
    assert best.metrics["eval_ref"] == pytest.approx(best_row["eval_ref"])
    assert best.manifest_hash == build_dataset([folder], "teleop").manifest_hash
    assert best.train_config["resolved"]["epochs"] == 8
    assert (tmp_path / "run" / "best.pt").stat().st_size < 10 * 2**20


def test_progress_file_tells_the_epoch_under_way(episodes, tmp_path, monkeypatch):
    import crp.train

    folder, _ = episodes
    ds = build_dataset([folder], "teleop")
    seen = []
    real = crp.train._ProgressFile.update

    def spy(self, epoch, samples, force=False):
        self.every_s = 0.0  # every step writes (the real file: at most once a second)
        real(self, epoch, samples, force)
        seen.append(json.loads(self.path.read_text()))

    monkeypatch.setattr(crp.train._ProgressFile, "update", spy)
    progress = tmp_path / "p" / "progress.json"
    train(tiny_cfg(tmp_path / "run", epochs=2, batch_size=64, progress_file=progress), dataset=ds)
    n = len(ds.train.obs)
    steps = -(-n // 64)
    assert [(r["epoch"], r["samples"]) for r in seen] == [
        (e, s) for e in range(2) for s in [0, *(min(64 * (k + 1), n) for k in range(steps))]
    ]
    assert all(r["epochs"] == 2 and r["of"] == n and r["epoch_s"] >= 0 for r in seen)
    assert seen[0]["epoch_s"] == 0.0 and not list(progress.parent.glob("*.tmp"))  # temp + rename


def test_resume_continues_exactly_where_it_stopped(episodes, tmp_path):
    folder, _ = episodes
    ds = build_dataset([folder], "teleop")
    full = train(tiny_cfg(tmp_path / "full", dropout=0.1), dataset=ds)
    train(tiny_cfg(tmp_path / "part", epochs=2, dropout=0.1), dataset=ds)
    resumed = train(tiny_cfg(tmp_path / "part", resume=True, dropout=0.1), dataset=ds)
    assert [r["epoch"] for r in resumed.history] == [0, 1, 2, 3]
    for a, b in zip(full.history, resumed.history):
        assert a["train_loss"] == pytest.approx(b["train_loss"], rel=1e-6)
        assert a["eval_ref"] == pytest.approx(b["eval_ref"], rel=1e-6)


def test_fused_layers_switch_picks_the_encoder_layers_training_runs(episodes, tmp_path, monkeypatch):
    import crp.fused_layers

    folder, _ = episodes
    ds = build_dataset([folder], "teleop")

    def no_fused_masks(shape, p, device):
        raise AssertionError("the fused layers ran")

    monkeypatch.setattr(crp.fused_layers, "dropout_keep_mask", no_fused_masks)
    with pytest.raises(AssertionError, match="fused layers ran"):  # the default trains through them
        train(tiny_cfg(tmp_path / "fused", epochs=1, dropout=0.1), dataset=ds)
    plain = train(tiny_cfg(tmp_path / "plain", epochs=1, dropout=0.1, fused_layers=False), dataset=ds)
    ckpt = load_checkpoint(plain.best_path, expect_hand=HAND, expect_layout="teleop")
    assert ckpt.train_config["fused_layers"] is False
    assert "fused_layers" not in ckpt.model_config.to_dict()  # a training choice, not part of the model
    assert np.isfinite(plain.history[0]["train_loss"])
    ckpt.build_model()  # the same weights load into the default (fused) model


def test_bad_runs_are_refused(episodes, tmp_path):
    folder, _ = episodes
    ds = build_dataset([folder], "teleop")
    train(tiny_cfg(tmp_path / "run", epochs=1), dataset=ds)
    with pytest.raises(TrainError, match="already holds a run"):
        train(tiny_cfg(tmp_path / "run", epochs=1), dataset=ds)
    with pytest.raises(TrainError, match="does not exist"):
        train(tiny_cfg(tmp_path / "empty", resume=True), dataset=ds)
    with pytest.raises(TrainError, match="does not match"):
        train(tiny_cfg(tmp_path / "other", layout="teleop_no_current"), dataset=ds)
    with pytest.raises(TrainError, match="--data"):
        train(tiny_cfg(tmp_path / "nodata"))
    with pytest.raises(TrainError, match="model config"):
        train(tiny_cfg(tmp_path / "run", resume=True, epochs=2, d_model=64), dataset=ds)
    empty_eval = replace(
        ds, eval=Samples(*(a[:0] for a in (ds.eval.obs, ds.eval.action, ds.eval.current, ds.eval.episode)))
    )
    with pytest.raises(TrainError, match="eval split is empty"):
        train(tiny_cfg(tmp_path / "noeval"), dataset=empty_eval)
    bad = replace(ds, train=replace(ds.train, obs=np.full_like(ds.train.obs, np.nan)))
    with pytest.raises(TrainError, match="non-finite"):
        train(tiny_cfg(tmp_path / "nan"), dataset=bad)


def test_torchrun_two_processes_match_one(episodes, tmp_path):
    folder, _ = episodes
    common = [
        "--data",
        str(folder),
        "--epochs",
        "3",
        "--lr",
        "3e-5",
        "--batch-size",
        "32",
        "--seed",
        "0",
        "--device",
        "cpu",
        "--threads",
        "1",
        "--no-progress",
        "--kl-anneal-epochs",
        "2",
    ]  # fmt: skip  (the same schedule as tiny_cfg's single-process run)
    for key, value in TINY.items():
        common += [f"--{key.replace('_', '-')}", str(value)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
        "-m", "crp.train", "--out", str(tmp_path / "ddp"), *common,
    ]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ddp = [json.loads(line) for line in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()]
    # A small lr: Adam divides by sqrt(v), so at a large lr float-order noise in near-zero
    # gradients grows into visibly different curves within a few epochs, hiding real mismatches.
    single = train(tiny_cfg(tmp_path / "single", folder, epochs=3, lr=3e-5)).history
    assert [r["epoch"] for r in ddp] == [0, 1, 2]
    ckpt = load_checkpoint(tmp_path / "ddp" / "best.pt")
    assert ckpt.train_config["world_size"] == 2
    for a, b in zip(single, ddp):
        # Same global batches, order and latent noise (dropout 0): equal up to float summation order.
        assert b["train_loss"] == pytest.approx(a["train_loss"], rel=1e-4)
        assert b["eval_ref"] == pytest.approx(a["eval_ref"], rel=1e-4)
    assert ddp[-1]["train_loss"] < 0.7 * ddp[0]["train_loss"]


def _contact_error(ckpt_path: Path, ds: Dataset, masks: dict[str, np.ndarray]) -> float:
    """Held-out MSE (rad^2) of the first predicted CRP frame on frames in contact."""
    ckpt = load_checkpoint(ckpt_path)
    model = ckpt.build_model()
    with torch.no_grad():
        pred = model(torch.from_numpy(ds.eval.obs)).chunk[:, 0].numpy()
    norm = ds.normalization.action
    err = (norm.denormalize(pred) - norm.denormalize(ds.eval.action[:, 0])) ** 2
    in_contact = np.zeros(len(ds.eval), dtype=bool)
    for e in np.unique(ds.eval.episode):
        rows = np.flatnonzero(ds.eval.episode == e)
        in_contact[rows] = masks[str(Path(ds.episodes[e]).resolve())]
    assert in_contact.sum() > 50
    return float(err[in_contact].mean())


def test_current_lowers_the_crp_error_in_contact(episodes, tmp_path):
    folder, masks = episodes
    errors = {}
    for layout in ("teleop", "teleop_no_current"):
        ds = build_dataset([folder], layout, eval_fraction=0.3)
        # kl_weight 1: with the paper's 1e-5 the training posterior can carry the answer, and with
        # latent zero at evaluation the comparison would be about that shortcut, not the current.
        result = train(tiny_cfg(tmp_path / layout, layout=layout, epochs=15, kl_weight=1.0), dataset=ds)
        errors[layout] = _contact_error(result.best_path, ds, masks)
    assert errors["teleop"] < 0.5 * errors["teleop_no_current"], errors
    assert math.isfinite(errors["teleop"])
