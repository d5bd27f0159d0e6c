"""CRP checkpoints: one `torch.save`d dict that `torch.load(weights_only=True)` can read.

Keys (all plain tensors, lists, dicts, strings, numbers):
    format, format_version, software_version
    weights          state_dict of `CRPModel` (tensors)
    model_config     `ModelConfig.to_dict()`
    normalization    `crp.data.Normalization.to_dict()` with arrays as lists
    layout, H, K     observation layout name and horizons
    hand, joint_names  the hand's registry name and joint order
    manifest_hash    hash of the episode files the model was trained on
    train_config     the training `Config` as a dict
    epoch, metrics   training epoch (0-based) and its figures

`load_checkpoint` checks the hand, joint order and layout against what the
caller expects and raises `CheckpointMismatchError` naming both sides.
Optimizer state for `--resume` lives in a separate file (see crp.train), so
a shipped checkpoint stays small.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from crp.errors import CheckpointError, CheckpointMismatchError
from crp.model import CRPModel, ModelConfig
from hands.spec import HandSpec

FORMAT = "cat-studio-crp"
FORMAT_VERSION = 1
MAX_BYTES = 10 * 1024 * 1024
REQUIRED_KEYS = (
    "format",
    "format_version",
    "weights",
    "model_config",
    "normalization",
    "layout",
    "H",
    "K",
    "hand",
    "joint_names",
    "manifest_hash",
    "train_config",
    "epoch",
    "metrics",
    "software_version",
)


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("cat-studio")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "0+source"


def to_plain(obj, where: str = "checkpoint"):
    """Convert `obj` to what weights_only loading accepts (dict/list/str/number/bool/None/tensor)."""
    if isinstance(obj, torch.Tensor | str | bool | int | float) or obj is None:
        return obj
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, os.PathLike):
        return str(obj)
    if isinstance(obj, dict):
        return {str(k): to_plain(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise CheckpointError(f"{where}: cannot store a {type(obj).__name__} in a checkpoint (plain data only)")


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint. `build_model()` returns the model in eval mode with its weights."""

    path: Path
    weights: dict
    model_config: ModelConfig
    normalization: dict
    layout: str
    H: int
    K: int
    hand: str
    joint_names: tuple[str, ...]
    manifest_hash: str
    train_config: dict
    epoch: int
    metrics: dict
    software_version: str

    def build_model(self) -> CRPModel:
        model = CRPModel(self.model_config)
        try:
            model.load_state_dict(self.weights, strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f"{self.path}: weights do not fit the stored model config: {exc}") from None
        return model.eval()


def save_checkpoint(
    path: str | os.PathLike,
    *,
    model: CRPModel,
    normalization: dict,
    layout: str,
    hand: str,
    joint_names: tuple[str, ...] | list[str],
    manifest_hash: str,
    train_config: dict,
    epoch: int,
    metrics: dict,
) -> Path:
    """Write a checkpoint atomically (temp file + rename); raises if it would exceed 10 MB."""
    path = Path(path)
    model = getattr(model, "module", model)  # unwrap DistributedDataParallel
    cfg: ModelConfig = model.cfg
    blob = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "software_version": software_version(),
        "weights": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "model_config": cfg.to_dict(),
        "normalization": to_plain(normalization, "normalization"),
        "layout": str(layout),
        "H": int(cfg.H),
        "K": int(cfg.K),
        "hand": str(hand),
        "joint_names": [str(j) for j in joint_names],
        "manifest_hash": str(manifest_hash),
        "train_config": to_plain(train_config, "train_config"),
        "epoch": int(epoch),
        "metrics": to_plain(metrics, "metrics"),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    size = tmp.stat().st_size
    if size > MAX_BYTES:
        tmp.unlink()
        raise CheckpointError(f"{path}: checkpoint would be {size / 2**20:.1f} MB, over the 10 MB limit")
    os.replace(tmp, path)
    return path


def _expect_name_and_joints(expect_hand: HandSpec | str) -> tuple[str, tuple[str, ...] | None]:
    if isinstance(expect_hand, HandSpec):
        return expect_hand.name, tuple(expect_hand.joint_names)
    return str(expect_hand), None


def load_checkpoint(
    path: str | os.PathLike,
    expect_hand: HandSpec | str | None = None,
    expect_layout: str | None = None,
) -> Checkpoint:
    """Read and validate a checkpoint.

    expect_hand:   a HandSpec (checks name and joint order) or a hand name; None skips the check
    expect_layout: observation layout name; None skips the check
    Raises CheckpointError (missing/corrupt/wrong format) or CheckpointMismatchError.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated or foreign files
        raise CheckpointError(f"checkpoint {path} cannot be read: {exc}") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise CheckpointError(
            f"{path} is not a CAT Studio CRP checkpoint (format {found!r}, expected {FORMAT!r})"
        )
    if blob["format_version"] > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format_version {blob['format_version']} is newer than this "
            f"software reads ({FORMAT_VERSION})"
        )
    missing = [k for k in REQUIRED_KEYS if k not in blob]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks keys {missing}")
    ckpt = Checkpoint(
        path=path,
        weights=blob["weights"],
        model_config=ModelConfig.from_dict(blob["model_config"]),
        normalization=blob["normalization"],
        layout=blob["layout"],
        H=int(blob["H"]),
        K=int(blob["K"]),
        hand=blob["hand"],
        joint_names=tuple(blob["joint_names"]),
        manifest_hash=blob["manifest_hash"],
        train_config=blob["train_config"],
        epoch=int(blob["epoch"]),
        metrics=blob["metrics"],
        software_version=blob["software_version"],
    )
    check_checkpoint(ckpt, expect_hand, expect_layout)
    if ckpt.model_config.H != ckpt.H or ckpt.model_config.K != ckpt.K:
        raise CheckpointError(
            f"{path}: H/K ({ckpt.H}, {ckpt.K}) disagree with the model config "
            f"({ckpt.model_config.H}, {ckpt.model_config.K})"
        )
    return ckpt


def check_checkpoint(
    ckpt: Checkpoint, expect_hand: HandSpec | str | None = None, expect_layout: str | None = None
) -> None:
    """Raise CheckpointMismatchError when `ckpt` is for another hand, joint order or layout."""
    if expect_hand is not None:
        name, joints = _expect_name_and_joints(expect_hand)
        if ckpt.hand != name:
            raise CheckpointMismatchError(
                f"checkpoint {ckpt.path} is for hand {ckpt.hand!r}, expected hand {name!r}"
            )
        if joints is not None and ckpt.joint_names != joints:
            diff = [
                f"{i}: {a!r} vs {b!r}" for i, (a, b) in enumerate(zip(joints, ckpt.joint_names)) if a != b
            ]
            raise CheckpointMismatchError(
                f"checkpoint {ckpt.path} joint order differs from hand {name!r}: "
                f"expected {len(joints)} joints, found {len(ckpt.joint_names)}; "
                f"first differences (expected vs found): {diff[:3]}"
            )
    if expect_layout is not None and ckpt.layout != expect_layout:
        raise CheckpointMismatchError(
            f"checkpoint {ckpt.path} has observation layout {ckpt.layout!r}, expected {expect_layout!r}"
        )


def untrained_checkpoint(path: str | Path, spec: HandSpec, layout: str = "teleop") -> Path:
    """A CRP checkpoint with random weights (seed 0), the paper's model size and unit normalization.

    For timing and plumbing (benchmarks, UI tests): inference cost does not depend on the weights.
    """
    from crp.data import get_layout  # crp.data does not import this module; kept local anyway

    lay, n = get_layout(layout), spec.n_joints
    mc = ModelConfig(
        obs_dim=lay.obs_dim(n), act_dim=lay.act_dim(n), n_current=n, use_current_head=lay.current
    )
    torch.manual_seed(0)
    norm = {
        "obs": {"lo": [-1.0] * mc.obs_dim, "hi": [1.0] * mc.obs_dim},
        "action": {"lo": [float(x) for x in spec.lower], "hi": [float(x) for x in spec.upper]},
        "current": {"lo": [-1.0] * n, "hi": [1.0] * n},
    }
    return save_checkpoint(
        path,
        model=CRPModel(mc),
        normalization=norm,
        layout=layout,
        hand=spec.name,
        joint_names=spec.joint_names,
        manifest_hash="untrained",
        train_config={},
        epoch=0,
        metrics={},
    )
