"""`cat-studio average`: one checkpoint whose weights are the mean of several saved epochs of one run.

Why: the closed-loop grasp outcome of a teleop CRP model swings between saved epochs of the same run
far more than its held-out loss does (the shipped foam-cup run, novice + skilled, 30 trials each:
epoch 6 deformed 0 % but lifted 37 %, epoch 8 deformed 53 %, epoch 10 deformed 20 %; eval_ref
0.0034-0.0032). Averaging the weights of late epochs of one run (stochastic weight averaging,
Izmailov et al. 2018) gives a model between those grips; choose which epochs by rollouts on
validation seeds, never on the trial seeds a report uses.

Only checkpoints of one training run average: the same hand, joint order, layout, model config,
normalization and data manifest; anything else is refused naming the file and the key.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from crp.errors import CheckpointError

SAME = ("hand", "joint_names", "layout", "H", "K", "manifest_hash")


@dataclass(frozen=True)
class Config:
    """Average the weights of checkpoints saved by one training run into one checkpoint."""

    checkpoints: Annotated[tuple[Path, ...], tyro.conf.Positional]
    """two or more checkpoints of the same run (e.g. runs/tw/epoch_0006.pt runs/tw/epoch_0008.pt)"""
    out: Path = Path("averaged.pt")
    """where to write the averaged checkpoint"""

    def validate(self) -> None:
        from hands.argcheck import fail

        if len(self.checkpoints) < 2:
            raise fail(self, "checkpoints", "two or more checkpoint files", name="CHECKPOINTS")
        if self.out.resolve() in {p.resolve() for p in self.checkpoints}:
            raise fail(self, "out", "a file that is not one of the checkpoints it averages")


def average_checkpoints(paths, out) -> Path:
    """Write the checkpoint whose floating-point weights are the mean of `paths`' (integer buffers
    from the last one); metadata from the last one, plus `averaged_from` in train_config and metrics.
    Raises CheckpointError when the checkpoints are not of one run."""
    import torch

    from crp.checkpoint import load_checkpoint, save_checkpoint

    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise CheckpointError(f"averaging needs two or more checkpoints, got {len(paths)}")
    ckpts = [load_checkpoint(p) for p in paths]
    ref = ckpts[-1]
    for c in ckpts[:-1]:
        for key in SAME:
            if getattr(c, key) != getattr(ref, key):
                raise CheckpointError(
                    f"{c.path}: {key} {getattr(c, key)!r} differs from {ref.path}'s {getattr(ref, key)!r}: "
                    "only checkpoints of one training run average"
                )
        if c.model_config != ref.model_config:
            raise CheckpointError(f"{c.path}: model_config differs from {ref.path}'s")
        if c.normalization != ref.normalization:  # plain data as saved (crp.checkpoint.to_plain)
            raise CheckpointError(f"{c.path}: normalization differs from {ref.path}'s (another dataset?)")
        if set(c.weights) != set(ref.weights):
            raise CheckpointError(f"{c.path}: weight names differ from {ref.path}'s")
    weights = {}
    for name, w in ref.weights.items():
        if w.is_floating_point():
            weights[name] = torch.stack([c.weights[name].double() for c in ckpts]).mean(0).to(w.dtype)
        else:
            weights[name] = w.clone()
    model = ref.build_model()
    model.load_state_dict(weights, strict=True)
    sources = [{"file": c.path.name, "epoch": c.epoch} for c in ckpts]
    return save_checkpoint(
        out,
        model=model,
        normalization=ref.normalization,
        layout=ref.layout,
        hand=ref.hand,
        joint_names=ref.joint_names,
        manifest_hash=ref.manifest_hash,
        train_config={**ref.train_config, "averaged_from": sources},
        epoch=ref.epoch,
        metrics={**ref.metrics, "averaged_from": sources},
    )


def main(cfg: Config) -> int:
    path = average_checkpoints(cfg.checkpoints, cfg.out)
    epochs = ", ".join(str(p) for p in cfg.checkpoints)
    print(f"averaged {len(cfg.checkpoints)} checkpoints ({epochs}) -> {path}")
    return 0
