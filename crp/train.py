"""`cat-studio train`: fit a CRP model on recorded episodes (paper appendix "Training Objective and
Schedule").

Loss per batch (normalized units):
    L = L_ref + lambda_KL(e) * KL + lambda_cur * L_cur
    L_ref  MSE between the predicted and demonstrated CRP chunk (B, K, A)
    KL     ACT-style posterior vs N(0, I), summed over latent dims, mean over the batch
    L_cur  MSE of the auxiliary smoothed-current head (only layouts that observe current)
    lambda_KL(e) = kl_weight * min(1, (e + 1) / kl_anneal_epochs)

Held-out evaluation runs every epoch as deployed: latent zero, no dropout;
`eval_ref` is the held-out chunk MSE and picks `best.pt`.

Files in `--out`:
    metrics.jsonl      one JSON object per epoch (losses, lambda_KL, lr and the epoch's last lr, time,
                       samples/s)
    --progress-file    (optional, anywhere) the epoch under way: samples done of how many, rewritten
                       about once a second, so a watcher sees progress inside a long epoch
    epoch_XXXX.pt      a checkpoint every `checkpoint_every` epochs (the newest `keep_checkpoints`)
    best.pt            lowest eval_ref so far; the one to ship
    train_state.pt     model + optimizer + RNG + history for `--resume` (not a shipped checkpoint)

Presets (`--preset`):
    paper  300 epochs, lr 1e-4, batch 32, KL 1e-5 annealed over 100 epochs (the paper's table)
    quick  30 epochs, lr 3e-4, batch 64, KL 1.0 annealed over 10 epochs: sized so ~100 episodes of
           ~300 frames train in under 15 min on two CPU cores. The larger batch halves the
           per-sample overhead of small CPU matmuls; the higher lr makes up for fewer steps.
Explicit `--epochs/--lr/--batch-size/--kl-weight/--kl-anneal-epochs` override the preset.
Learning rate (`--lr-schedule`): constant (the paper's and ACT's), or cosine from lr at the run's
first step to lr * lr_min_ratio at its last, set per step (a resumed run continues the curve).

Scale-out: `torchrun --nproc_per_node N -m crp.train --data ...` runs DistributedDataParallel
(gloo on CPU, NCCL on CUDA). `batch_size` is the global batch: every rank draws the same
seeded permutation and latent noise, takes a contiguous share of each global batch and
weights its loss by its share, so the averaged gradient is the single-process one and the
loss curve matches a single-process run (dropout masks are drawn per rank; with dropout 0 the
runs agree up to float summation order). Rank 0 writes every file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.distributed as dist

from crp.checkpoint import save_checkpoint, to_plain
from crp.errors import TrainError
from crp.model import CRPModel, ModelConfig

TRAIN_STATE = "train_state.pt"
METRICS = "metrics.jsonl"
BEST = "best.pt"
MAX_FRAMES = 1000  # H and K above this are a typo (paper: 10); windows cost N * H * D memory
MODEL_SIZES = ("feature_dim", "d_model", "n_layers", "n_heads", "ff_dim", "latent_dim", "conv_channels")


@dataclass(frozen=True)
class Preset:
    epochs: int
    lr: float
    batch_size: int
    kl_anneal_epochs: int
    kl_weight: float


PRESETS: dict[str, Preset] = {
    "paper": Preset(epochs=300, lr=1e-4, batch_size=32, kl_anneal_epochs=100, kl_weight=1e-5),
    # KL 1.0, not the paper's 1e-5: on small sets the training posterior (which sees the future
    # chunk) otherwise carries the answer and the held-out error, with latent zero, rises from
    # the first epoch (crp/checkpoints/README.md has the measurements).
    "quick": Preset(epochs=30, lr=3e-4, batch_size=64, kl_anneal_epochs=10, kl_weight=1.0),
}


@dataclass(frozen=True)
class Config:
    """Train a CRP predictor on folders of episodes."""

    data: tuple[Path, ...] = ()
    """episode folders (or files) to train on"""
    skip_invalid: bool = False
    """leave out episode files that fail validation (saying how many) instead of refusing to train"""
    layout: str = "teleop"
    """observation layout (crp.data.LAYOUTS): teleop, teleop_wrist, teleop_wrist_cmd, policy (+_no_current)"""
    out: Path = Path("runs/crp")
    """run folder for checkpoints and metrics.jsonl"""
    preset: Literal["paper", "quick"] = "quick"
    epochs: int | None = None
    lr: float | None = None
    batch_size: int | None = None
    """global batch size (split across torchrun ranks)"""
    kl_weight: float | None = None
    """lambda_KL max (0 disables the KL term; None: the preset's, paper 1e-5, quick 1.0)"""
    kl_anneal_epochs: int | None = None
    current_weight: float = 0.1
    """lambda_cur of the auxiliary current loss (layouts that observe current)"""
    weight_decay: float = 1e-2
    lr_schedule: Literal["constant", "cosine"] = "constant"
    """constant (the paper's, ACT's) or cosine: per step from lr down to lr * lr_min_ratio at the
    last step of the run, so the last epochs move the weights little (their grip no longer swings
    from one saved epoch to the next as much)"""
    lr_min_ratio: float = 0.05
    """cosine: the last step's lr as a share of lr"""
    horizon: int = 10
    """H, observation frames"""
    chunk: int = 10
    """K, action frames"""
    eval_fraction: float = 0.2
    motion_eps: float | None = None
    """small-motion filter threshold (rad) for policy datasets; None keeps every chunk"""
    intent_from: Literal["command", "intent"] = "command"
    """teleop layouts: intent velocity from /action (the paper's) or from /intent (crp.data)"""
    action_ref: Literal["absolute", "relative", "command"] = "absolute"
    """action chunks as joint targets (the paper's), as offsets from the measured q at the chunk's
    first frame, or (teleop) from the operator's command there (crp.data; the policy adds it back)"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    seed: int = 0
    resume: bool = False
    """continue the run in --out from its train_state.pt"""
    checkpoint_every: int = 2
    keep_checkpoints: int = 3
    """periodic checkpoints kept on disk (0 keeps all)"""
    threads: int | None = None
    """torch CPU threads per process (None: torch's default)"""
    progress: bool = True
    progress_file: Path | None = None
    """a JSON file rank 0 rewrites about once a second: {"epoch", "epochs", "samples", "of", "epoch_s"}
    of the epoch under way (epoch 0-based, epoch_s: seconds since it began; the studio's Retrain
    reads it)"""
    fused_layers: bool = True
    """train the transformer layers through crp.fused_layers (~15 % faster CPU steps; same weights,
    same checkpoints); --no-fused-layers uses torch's nn.TransformerEncoderLayer as is"""
    # model size (defaults: crp.model.ModelConfig's, the paper's table)
    feature_dim: int = ModelConfig.feature_dim
    d_model: int = ModelConfig.d_model
    n_layers: int = ModelConfig.n_layers
    n_heads: int = ModelConfig.n_heads
    ff_dim: int = ModelConfig.ff_dim
    dropout: float = ModelConfig.dropout
    latent_dim: int = ModelConfig.latent_dim
    conv_channels: int = ModelConfig.conv_channels

    def validate(self) -> None:
        """Parse-time checks (`hands.argcheck`), run by `cat-studio` before any data is read."""
        from crp.data import LAYOUTS, DatasetError, find_episodes
        from hands import argcheck as a

        if not self.data:
            raise a.ConfigError("--data: expected episode folders or files to train on (none given)")
        a.existing_path(self, "data")
        try:
            find_episodes(self.data)
        except DatasetError as exc:
            raise a.ConfigError(f"--data: {exc}") from None
        a.one_of(self, "layout", LAYOUTS)
        a.out_dir(self, "out")
        a.out_file(self, "progress_file", ".json")
        out = Path(self.out)
        if self.resume and not (out / TRAIN_STATE).is_file():
            raise a.fail(self, "out", f"a run to continue with --resume ({out / TRAIN_STATE} does not exist)")
        if not self.resume and (out / METRICS).exists():
            raise a.fail(self, "out", f"a folder without a run in it ({METRICS} is there; pass --resume)")
        for name in ("epochs", "batch_size", "kl_anneal_epochs", "checkpoint_every", "threads"):
            a.at_least(self, name, 1)
        for name in ("horizon", "chunk"):
            a.at_least(self, name, 1, MAX_FRAMES, unit="frames")
        a.positive(self, "lr")
        for name in ("kl_weight", "current_weight", "weight_decay", "motion_eps"):
            a.at_least(self, name, 0.0)
        a.in_range(self, "lr_min_ratio", 0.0, 1.0)
        a.in_range(self, "eval_fraction", 0.0, 1.0, hi_open=True)
        a.in_range(self, "dropout", 0.0, 1.0, hi_open=True)
        a.at_least(self, "keep_checkpoints", 0)
        a.at_least(self, "seed", 0)
        for name in MODEL_SIZES:
            a.at_least(self, name, 1)
        if self.d_model % self.n_heads:
            raise a.fail(self, "n_heads", f"a divisor of --d-model {self.d_model}")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise a.fail(self, "device", "auto or cpu: torch sees no CUDA device on this machine")

    def hyper(self) -> Preset:
        """The preset with explicit overrides applied."""
        p = PRESETS[self.preset]
        return Preset(
            epochs=self.epochs if self.epochs is not None else p.epochs,
            lr=self.lr if self.lr is not None else p.lr,
            batch_size=self.batch_size if self.batch_size is not None else p.batch_size,
            kl_anneal_epochs=self.kl_anneal_epochs
            if self.kl_anneal_epochs is not None
            else p.kl_anneal_epochs,
            kl_weight=self.kl_weight if self.kl_weight is not None else p.kl_weight,
        )


@dataclass(frozen=True)
class TrainResult:
    best_path: Path
    history: list[dict]
    initial_eval: dict = field(default_factory=dict)  # eval figures before the first step
    out: Path | None = None


def kl_weight_at(epoch: int, max_weight: float, anneal_epochs: int) -> float:
    """lambda_KL(e) = max_weight * min(1, (e + 1) / anneal_epochs), e 0-based (paper eq. app_kl_anneal)."""
    if anneal_epochs < 1:
        raise TrainError(f"kl_anneal_epochs must be >= 1, got {anneal_epochs}")
    if max_weight < 0:
        raise TrainError(f"kl_weight must be >= 0, got {max_weight}")
    return max_weight * min(1.0, (epoch + 1) / anneal_epochs)


def lr_at(progress: float, lr: float, schedule: str, min_ratio: float) -> float:
    """The learning rate at `progress` = step / (the run's steps - 1), 0..1 (module docstring)."""
    if schedule == "constant":
        return lr
    if schedule == "cosine":
        p = min(1.0, max(0.0, progress))
        return lr * (min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * p)))
    raise TrainError(f"unknown lr schedule {schedule!r}; available: constant, cosine")


def layout_observes_current(layout: str) -> bool:
    """Whether observation layout `layout` feeds current to the model (so the current head is trained)."""
    from crp.data import LAYOUTS

    if layout not in LAYOUTS:
        raise TrainError(f"unknown observation layout {layout!r}; available: {', '.join(LAYOUTS)}")
    return bool(LAYOUTS[layout].current)


# --- distributed set-up ------------------------------------------------------------------------


@dataclass(frozen=True)
class _Dist:
    rank: int
    world: int
    device: torch.device
    owns_group: bool  # we called init_process_group, so we tear it down

    @property
    def main(self) -> bool:
        return self.rank == 0


def _pick_device(pref: str, local_rank: int) -> torch.device:
    if pref == "cuda" and not torch.cuda.is_available():
        raise TrainError("--device cuda was asked for, but torch sees no CUDA device")
    if pref == "cuda" or (pref == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device("cpu")


def _init_distributed(cfg: Config) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = _pick_device(cfg.device, local_rank)
    if world <= 1:
        return _Dist(0, 1, device, owns_group=False)
    owns = not dist.is_initialized()
    if owns:
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    return _Dist(dist.get_rank(), dist.get_world_size(), device, owns_group=owns)


def _all_sum(values: list[float], d: _Dist) -> list[float]:
    if d.world == 1:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=d.device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t.tolist()


# --- data ----------------------------------------------------------------------------------------


def _load_dataset(cfg: Config):
    from crp.data import build_dataset

    if not cfg.data:
        raise TrainError("no training data: pass --data DIR [DIR ...]")
    ds = build_dataset(
        list(cfg.data),
        cfg.layout,
        H=cfg.horizon,
        K=cfg.chunk,
        eval_fraction=cfg.eval_fraction,
        seed=cfg.seed,
        motion_eps=cfg.motion_eps,
        intent_from=cfg.intent_from,
        action_ref=cfg.action_ref,
        skip_invalid=cfg.skip_invalid,
    )
    if ds.skipped and int(os.environ.get("RANK", "0")) == 0:
        total = len(ds.skipped) + len(ds.episodes)
        print(f"train: --skip-invalid left out {len(ds.skipped)} of {total} episode files:", file=sys.stderr)
        for bad in ds.skipped:
            print(f"  {bad}", file=sys.stderr)
    return ds


def _check_dataset(cfg: Config, ds) -> None:
    if ds.layout != cfg.layout or ds.H != cfg.horizon or ds.K != cfg.chunk:
        raise TrainError(
            f"dataset (layout {ds.layout!r}, H {ds.H}, K {ds.K}) does not match the training config "
            f"(layout {cfg.layout!r}, H {cfg.horizon}, K {cfg.chunk})"
        )
    for split in ("train", "eval"):
        s = getattr(ds, split)
        n = len(s.obs)
        if n == 0:
            raise TrainError(f"the {split} split is empty: need more episodes or another eval_fraction")
        want = {"obs": (n, ds.H, ds.obs_dim), "action": (n, ds.K, ds.act_dim)}
        for key, shape in want.items():
            if tuple(getattr(s, key).shape) != shape:
                raise TrainError(
                    f"dataset {split}.{key} has shape {tuple(getattr(s, key).shape)}, expected {shape}"
                )
        if s.current.ndim != 2 or len(s.current) != n:
            raise TrainError(f"dataset {split}.current has shape {s.current.shape}, expected ({n}, n_joints)")
        for key in ("obs", "action", "current"):
            if not np.all(np.isfinite(getattr(s, key))):
                raise TrainError(f"dataset {split}.{key} holds non-finite values")


def _tensors(samples, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return tuple(
        torch.as_tensor(np.asarray(getattr(samples, k)), dtype=torch.float32).to(device)
        for k in ("obs", "action", "current")
    )


# --- one epoch -----------------------------------------------------------------------------------


def _epoch_generator(seed: int, epoch: int) -> torch.Generator:
    """The epoch's shuffle and latent-noise stream: a CPU generator, so every rank and device draws alike."""
    return torch.Generator().manual_seed(int(seed) * 100_003 + int(epoch))


def _rank_slice(global_batch: int, d: _Dist) -> slice:
    """This rank's contiguous share of a global batch (sizes differ by at most one)."""
    return slice(global_batch * d.rank // d.world, global_batch * (d.rank + 1) // d.world)


def _per_sample_losses(model, obs, action, current, noise, use_current: bool):
    """(b,) chunk MSE, KL and current MSE per sample, so ranks can weight by their share."""
    out = model(obs, action, noise)
    ref = (out.chunk - action).pow(2).mean(dim=(1, 2))
    kl = (-0.5 * (1 + out.logvar - out.mu.pow(2) - out.logvar.exp())).sum(dim=1)
    cur = (out.current_pred - current).pow(2).mean(dim=1) if use_current else torch.zeros_like(ref)
    return ref, kl, cur


def _evaluate(model: CRPModel, data, d: _Dist, use_current: bool, batch: int = 1024) -> dict:
    """Held-out figures as deployed (latent 0, eval mode), each rank a shard, summed across ranks."""
    obs, action, current = data
    n = len(obs)
    shard = range(d.rank, n, d.world)
    sums = [0.0, 0.0, 0.0]  # sum of per-sample ref MSE, per-sample cur MSE, count
    was_training = model.training
    model.eval()
    with torch.no_grad():
        idx_all = torch.tensor(list(shard), dtype=torch.long, device=obs.device)
        for start in range(0, len(idx_all), batch):
            idx = idx_all[start : start + batch]
            out = model(obs[idx])
            sums[0] += (out.chunk - action[idx]).pow(2).mean(dim=(1, 2)).sum().item()
            if use_current:
                sums[1] += (out.current_pred - current[idx]).pow(2).mean(dim=1).sum().item()
            sums[2] += len(idx)
    model.train(was_training)
    ref, cur, count = _all_sum(sums, d)
    return {"eval_ref": ref / count, "eval_cur": cur / count if use_current else None}


class _ProgressFile:
    """`--progress-file`: the epoch under way, rewritten atomically at most every `every_s` seconds."""

    def __init__(self, path: Path, epochs: int, n_train: int, every_s: float = 1.0):
        self.path, self.epochs, self.n_train, self.every_s = Path(path), epochs, n_train, every_s
        self._last = -math.inf
        self._epoch, self._t0 = -1, 0.0

    def update(self, epoch: int, samples: int, force: bool = False) -> None:
        now = time.monotonic()
        if epoch != self._epoch:
            self._epoch, self._t0 = epoch, now
        if not force and now - self._last < self.every_s:
            return
        self._last = now
        row = {"epoch": epoch, "epochs": self.epochs, "samples": samples, "of": self.n_train}
        row["epoch_s"] = now - self._t0  # since the epoch began
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(json.dumps(row))
        os.replace(tmp, self.path)


def _train_epoch(
    model, ddp_model, opt, data, global_batch, lam_kl, cfg, use_current, d, bar, epoch, report=None, lr=None
):
    """One pass over the training split in the order a single process would take.

    Every rank draws the same permutation and latent noise from `_epoch_generator`; a global batch
    of `global_batch` samples is split into contiguous rank shares, and each rank's loss is its
    per-sample sum times world / global_batch, so DDP's gradient average is the global batch mean
    (uneven shares included). A trailing batch with fewer samples than ranks is skipped (world > 1 only).
    lr: (base lr, epochs of the run): each step's lr follows `cfg.lr_schedule`; None leaves the
    optimizer's lr as it is.
    """
    obs, action, current = data
    n, dev, latent = len(obs), obs.device, model.cfg.latent_dim
    g = _epoch_generator(cfg.seed, epoch)
    perm = torch.randperm(n, generator=g)
    params = [p for p in model.parameters() if p.requires_grad]
    ddp_model.train()
    sums = torch.zeros(5, dtype=torch.float64, device=dev)  # loss, ref, kl, cur (sample sums), count
    steps = -(-n // global_batch)
    for step, start in enumerate(range(0, n, global_batch)):
        if lr is not None:
            base, epochs = lr
            progress = (epoch * steps + step) / max(1, epochs * steps - 1)
            for group in opt.param_groups:
                group["lr"] = lr_at(progress, base, cfg.lr_schedule, cfg.lr_min_ratio)
        gidx = perm[start : start + global_batch]
        gb = len(gidx)
        noise_all = torch.randn(gb, latent, generator=g)
        if gb < d.world:
            break
        share = _rank_slice(gb, d)
        idx = gidx[share].to(dev, non_blocking=True)
        noise = noise_all[share].to(dev, non_blocking=True)
        ref, kl, cur = _per_sample_losses(ddp_model, obs[idx], action[idx], current[idx], noise, use_current)
        per_sample = ref + lam_kl * kl + cfg.current_weight * cur
        loss = per_sample.sum() * (d.world / gb)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        # After DDP's all-reduce every rank holds the same gradients, so all ranks stop together.
        gnorm = torch.nn.utils.get_total_norm([p.grad for p in params if p.grad is not None], foreach=True)
        if not torch.isfinite(gnorm):
            raise TrainError(
                f"loss became non-finite at epoch {epoch} step {step}: rank {d.rank} ref "
                f"{ref.mean().item()}, kl {kl.mean().item()}, cur {cur.mean().item()}, "
                f"grad norm {gnorm.item()}"
            )
        opt.step()
        with torch.no_grad():
            sums += torch.stack(
                [per_sample.sum(), ref.sum(), kl.sum(), cur.sum(), torch.tensor(float(len(idx)), device=dev)]
            ).double()
        if report is not None:
            report.update(epoch, min(start + gb, n))
        if bar is not None:
            bar.update(gb)
            if step % 10 == 0:
                s = sums.tolist()
                bar.set_postfix(loss=f"{s[0] / s[4]:.4f}", ref=f"{s[1] / s[4]:.4f}")
    loss, ref, kl, cur, count = _all_sum(sums.tolist(), d)
    return {
        "train_loss": loss / count,
        "train_ref": ref / count,
        "train_kl": kl / count,
        "train_cur": cur / count if use_current else None,
    }


# --- checkpoints and resume ---------------------------------------------------------------------


def _ckpt_meta(ds) -> dict:
    return {
        "normalization": ds.normalization.to_dict(),
        "layout": ds.layout,
        "hand": ds.hand,
        "joint_names": tuple(ds.joint_names),
        "manifest_hash": str(ds.manifest_hash),
    }


def _save_train_state(path: Path, model, opt, epoch: int, history: list[dict], best: dict) -> None:
    blob = {
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "model_config": model.cfg.to_dict(),
        "optimizer": opt.state_dict(),
        "epoch": epoch,  # last completed epoch (0-based)
        "history": to_plain(history),
        "best": to_plain(best),
        "torch_rng": torch.get_rng_state(),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)


def _load_train_state(out: Path, model: CRPModel, opt) -> tuple[int, list[dict], dict]:
    path = out / TRAIN_STATE
    if not path.is_file():
        raise TrainError(f"--resume: {path} does not exist (no run to continue in {out})")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if blob["model_config"] != model.cfg.to_dict():
        raise TrainError(
            f"--resume: {path} was trained with model config {blob['model_config']}, "
            f"this run builds {model.cfg.to_dict()}"
        )
    model.load_state_dict(blob["model"])
    opt.load_state_dict(blob["optimizer"])
    torch.set_rng_state(blob["torch_rng"])
    return int(blob["epoch"]) + 1, list(blob["history"]), dict(blob["best"])


def _write_metrics(out: Path, history: list[dict]) -> None:
    tmp = out / (METRICS + ".tmp")
    tmp.write_text("".join(json.dumps(row) + "\n" for row in history))
    os.replace(tmp, out / METRICS)


def _prune(out: Path, keep: int) -> None:
    if keep <= 0:
        return
    for old in sorted(out.glob("epoch_*.pt"))[:-keep]:
        old.unlink()


# --- entry points ------------------------------------------------------------------------------


def train(cfg: Config, dataset=None) -> TrainResult:
    """Train on `dataset` (a `crp.data.Dataset`) or, when None, on `build_dataset(cfg.data, ...)`.

    Returns the path of best.pt and the per-epoch history (what metrics.jsonl holds).
    Works alone or as one torchrun rank (WORLD_SIZE set in the environment).
    """
    hp = cfg.hyper()
    if hp.epochs < 1 or hp.batch_size < 1 or hp.lr <= 0:
        raise TrainError(f"bad hyperparameters: {hp}")
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    d = _init_distributed(cfg)
    try:
        return _train(cfg, hp, dataset, d)
    finally:
        if d.owns_group:
            dist.destroy_process_group()


def _train(cfg: Config, hp: Preset, ds, d: _Dist) -> TrainResult:
    if hp.batch_size < d.world:
        raise TrainError(f"batch_size {hp.batch_size} is smaller than the {d.world} torchrun ranks")
    out = Path(cfg.out)
    if d.main and not cfg.resume and (out / METRICS).exists():
        raise TrainError(f"{out} already holds a run ({METRICS}); pass --resume or choose another --out")
    if ds is None:
        ds = _load_dataset(cfg)
    _check_dataset(cfg, ds)
    from crp.data import get_layout

    use_current = get_layout(ds.layout).current
    model_cfg = ModelConfig(
        obs_dim=ds.obs_dim,
        act_dim=ds.act_dim,
        n_current=int(ds.train.current.shape[1]),
        H=ds.H,
        K=ds.K,
        feature_dim=cfg.feature_dim,
        conv_channels=cfg.conv_channels,
        d_model=cfg.d_model,
        n_layers=cfg.n_layers,
        n_heads=cfg.n_heads,
        ff_dim=cfg.ff_dim,
        dropout=cfg.dropout,
        latent_dim=cfg.latent_dim,
        use_current_head=use_current,
    )
    torch.manual_seed(cfg.seed)
    model = CRPModel(model_cfg, fused_layers=cfg.fused_layers).to(d.device)
    # fused: one kernel per parameter for the whole AdamW update (same update rule, CPU and CUDA)
    # instead of ~10 small ops per parameter per step.
    opt = torch.optim.AdamW(model.parameters(), lr=hp.lr, weight_decay=cfg.weight_decay, fused=True)
    start, history, best = 0, [], {"eval_ref": math.inf, "epoch": -1}
    if cfg.resume:
        start, history, best = _load_train_state(out, model, opt)
    else:
        torch.manual_seed(cfg.seed + 1000 * d.rank)  # per-rank dropout / latent noise
    ddp_model = model
    if d.world > 1:
        ddp_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[d.device.index] if d.device.type == "cuda" else None
        )
    train_data = _tensors(ds.train, d.device)
    eval_data = _tensors(ds.eval, d.device)
    n_train = len(train_data[0])
    meta = _ckpt_meta(ds)
    train_cfg = {**dataclasses.asdict(cfg), "resolved": dataclasses.asdict(hp), "world_size": d.world}
    initial = _evaluate(model, eval_data, d, use_current) if start == 0 else {}
    if d.main:
        out.mkdir(parents=True, exist_ok=True)

    bar = None
    if d.main and cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=(hp.epochs - start) * n_train, unit="sample", dynamic_ncols=True)
    report = None
    if d.main and cfg.progress_file is not None:
        Path(cfg.progress_file).parent.mkdir(parents=True, exist_ok=True)
        report = _ProgressFile(cfg.progress_file, hp.epochs, n_train)
    try:
        for epoch in range(start, hp.epochs):
            t0 = time.perf_counter()
            lam_kl = kl_weight_at(epoch, hp.kl_weight, hp.kl_anneal_epochs)
            if bar is not None:
                bar.set_description(f"epoch {epoch + 1}/{hp.epochs}")
            if report is not None:
                report.update(epoch, 0, force=True)
            row = {"epoch": epoch}
            row |= _train_epoch(
                model,
                ddp_model,
                opt,
                train_data,
                hp.batch_size,
                lam_kl,
                cfg,
                use_current,
                d,
                bar,
                epoch,
                report,
                lr=(hp.lr, hp.epochs),
            )
            train_seconds = time.perf_counter() - t0
            row |= _evaluate(model, eval_data, d, use_current)
            row |= {
                "kl_weight": lam_kl,
                "lr": hp.lr,
                "lr_end": opt.param_groups[0]["lr"],  # the epoch's last step's (lr_schedule)
                "seconds": time.perf_counter() - t0,
                "samples_per_s": n_train / train_seconds,
            }
            improved = row["eval_ref"] < best["eval_ref"]
            row["best"] = improved
            history.append(row)
            if bar is not None:
                bar.set_postfix(ref=f"{row['train_ref']:.4f}", eval=f"{row['eval_ref']:.4f}")
            if not d.main:
                continue
            _write_metrics(out, history)
            if improved:
                best = {"eval_ref": row["eval_ref"], "epoch": epoch}
                save_checkpoint(
                    out / BEST, model=model, train_config=train_cfg, epoch=epoch, metrics=row, **meta
                )
            last = epoch == hp.epochs - 1
            if (epoch + 1) % cfg.checkpoint_every == 0 or last:
                save_checkpoint(
                    out / f"epoch_{epoch + 1:04d}.pt",
                    model=model,
                    train_config=train_cfg,
                    epoch=epoch,
                    metrics=row,
                    **meta,
                )
                _prune(out, cfg.keep_checkpoints)
                _save_train_state(out / TRAIN_STATE, model, opt, epoch, history, best)
    finally:
        if bar is not None:
            bar.close()
    if d.world > 1:
        dist.barrier()  # rank 0's files are complete before anyone returns
    return TrainResult(best_path=out / BEST, history=history, initial_eval=initial, out=out)


def main(cfg: Config) -> int:
    from crp.episode_scan import InvalidEpisodesError

    try:
        result = train(cfg)
    except InvalidEpisodesError as exc:  # every invalid file on its own line, as `inspect` lists them
        for bad in exc.invalid:
            print(bad, file=sys.stderr)
        print(
            f"train: {len(exc.invalid)} of {exc.total} episode files are invalid; fix or remove them, or "
            f"pass --skip-invalid to train on the other {exc.total - len(exc.invalid)}",
            file=sys.stderr,
        )
        return 2
    if int(os.environ.get("RANK", "0")) == 0 and result.history:
        last = result.history[-1]
        print(
            f"trained {len(result.history)} epochs: eval_ref {last['eval_ref']:.5f}; "
            f"best {result.best_path} (epoch {min(result.history, key=lambda r: r['eval_ref'])['epoch']})"
        )
    return 0


if __name__ == "__main__":  # torchrun -m crp.train: the checks `cat-studio train` runs, then train
    import tyro

    from hands.argcheck import ConfigError, validate_config

    cfg = tyro.cli(Config)
    try:
        validate_config(cfg)
    except ConfigError as exc:
        print(f"crp.train: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    raise SystemExit(main(cfg))
