"""`cat-studio average`: the averaged checkpoint holds the mean weights of one run's epochs, loads
as a policy, and checkpoints of different runs are refused naming the file and what differs."""

import torch

from app import cli
from crp.average import average_checkpoints
from crp.checkpoint import load_checkpoint, save_checkpoint, untrained_checkpoint
from crp.policy import CRPPolicy
from hands import get_hand


def _perturbed(src, dst, scale, seed, **changes):
    """A copy of checkpoint `src` with every float weight moved by scale * noise (another epoch)."""
    c = load_checkpoint(src)
    gen = torch.Generator().manual_seed(seed)
    model = c.build_model()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(scale * torch.randn(p.shape, generator=gen))
    meta = dict(
        normalization=c.normalization,
        layout=c.layout,
        hand=c.hand,
        joint_names=c.joint_names,
        manifest_hash=c.manifest_hash,
        train_config=c.train_config,
        epoch=seed,
        metrics={"eval_ref": 0.1 * seed},
    )
    meta.update(changes)
    return save_checkpoint(dst, model=model, **meta)


def test_average_is_the_mean_of_the_weights_and_loads_as_a_policy(tmp_path, capsys):
    spec = get_hand("leap")
    base = untrained_checkpoint(tmp_path / "base.pt", spec, layout="teleop_wrist")
    paths = [_perturbed(base, tmp_path / f"epoch_{e:04d}.pt", 0.05, e) for e in (6, 8, 10)]
    out = tmp_path / "avg.pt"
    assert cli.main(["average", *map(str, paths), "--out", str(out)]) == 0
    assert "averaged 3 checkpoints" in capsys.readouterr().out
    avg = load_checkpoint(out, expect_hand=spec, expect_layout="teleop_wrist")
    loaded = [load_checkpoint(p) for p in paths]
    for name, w in avg.weights.items():
        if w.is_floating_point():
            mean = sum(c.weights[name].double() for c in loaded) / 3
            torch.testing.assert_close(w.double(), mean, rtol=0, atol=1e-6)
    moved = [
        n
        for n, w in avg.weights.items()
        if w.is_floating_point() and not torch.equal(w, loaded[-1].weights[n])
    ]
    assert moved, "the average differs from the last epoch"
    assert [s["epoch"] for s in avg.train_config["averaged_from"]] == [6, 8, 10]
    assert avg.epoch == 10 and avg.metrics["eval_ref"] == loaded[-1].metrics["eval_ref"]
    CRPPolicy.load(out, hand_spec=spec, M=3)  # the studio and the eval load it as any checkpoint


def test_checkpoints_of_different_runs_are_refused(tmp_path, capsys):
    spec = get_hand("leap")
    base = untrained_checkpoint(tmp_path / "base.pt", spec, layout="teleop_wrist")
    a = _perturbed(base, tmp_path / "a.pt", 0.01, 1)
    other_data = _perturbed(base, tmp_path / "b.pt", 0.01, 2, manifest_hash="another-dataset")
    assert cli.main(["average", str(a), str(other_data), "--out", str(tmp_path / "x.pt")]) == 1
    err = capsys.readouterr().err
    assert "a.pt: manifest_hash" in err and "one training run" in err
    assert not (tmp_path / "x.pt").exists()
    other_layout = untrained_checkpoint(tmp_path / "c.pt", spec, layout="teleop")
    try:
        average_checkpoints([other_layout, a], tmp_path / "y.pt")
    except Exception as exc:  # noqa: BLE001 - the message is what is checked
        assert "c.pt" in str(exc) and ("layout" in str(exc) or "H" in str(exc) or "model_config" in str(exc))
    else:
        raise AssertionError("a different layout averaged")
    # bad command lines: one checkpoint, or an --out that would overwrite an input
    assert cli.main(["average", str(a), "--out", str(tmp_path / "z.pt")]) == 2
    assert "expected two or more checkpoint files" in capsys.readouterr().err
    assert cli.main(["average", str(a), str(a), "--out", str(a)]) == 2
    assert "--out" in capsys.readouterr().err
