"""crp.model: shapes for every observation layout, latent handling, the KL term, config checks."""

from __future__ import annotations

import math

import pytest
import torch

import crp.model
from crp.data import LAYOUTS
from crp.errors import CheckpointError
from crp.model import (
    CRPModel,
    FastDropoutEncoderLayer,
    ModelConfig,
    count_parameters,
    dropout_keep_mask,
    fast_dropout,
    kl_divergence,
)
from hands.spec import get_hand

torch.set_num_threads(1)
SMALL = dict(feature_dim=16, conv_channels=16, d_model=16, n_layers=1, n_heads=2, ff_dim=32, latent_dim=4)


def layout_config(layout: str, hand: str = "leap", **kw) -> ModelConfig:
    lay, n = LAYOUTS[layout], get_hand(hand).n_joints
    return ModelConfig(
        obs_dim=lay.obs_dim(n), act_dim=lay.act_dim(n), n_current=n, use_current_head=lay.current, **kw
    )


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("hand", ["leap", "dex3_left"])
def test_output_shapes_for_every_layout(layout, hand):
    cfg = layout_config(layout, hand, **SMALL)
    n = get_hand(hand).n_joints
    assert cfg.act_dim == n + (9 if LAYOUTS[layout].policy else 0)
    model = CRPModel(cfg)
    B = 3
    obs, action = torch.randn(B, cfg.H, cfg.obs_dim), torch.randn(B, cfg.K, cfg.act_dim)
    out = model(obs, action)
    assert out.chunk.shape == (B, cfg.K, cfg.act_dim)
    assert out.mu.shape == out.logvar.shape == (B, cfg.latent_dim)
    if LAYOUTS[layout].current:
        assert out.current_pred.shape == (B, n)
    else:
        assert out.current_pred is None and model.current_head is None
    inference = model.eval()(obs)
    assert inference.chunk.shape == (B, cfg.K, cfg.act_dim) and inference.mu is None


def test_paper_sized_model_fits_a_small_checkpoint():
    cfg = layout_config("teleop")
    assert (cfg.H, cfg.K, cfg.feature_dim, cfg.d_model, cfg.n_layers, cfg.n_heads) == (10, 10, 64, 128, 4, 4)
    assert cfg.dropout == pytest.approx(0.1)
    params = count_parameters(CRPModel(cfg))
    assert 100_000 < params < 10 * 2**20 / 4  # float32 weights stay under the 10 MB checkpoint limit


def test_inference_uses_latent_zero_and_ignores_the_rng():
    cfg = layout_config("teleop", **SMALL)
    model = CRPModel(cfg).eval()
    obs = torch.randn(2, cfg.H, cfg.obs_dim)
    torch.manual_seed(1)
    a = model(obs).chunk
    torch.manual_seed(2)
    b = model(obs).chunk
    assert torch.equal(a, b)
    # Latent zero is the style projection's bias; an all-zero posterior mean gives the same tokens.
    z = model.obs_encoder(obs)
    tokens = (model.z_proj(z) + model.style_proj(torch.zeros(2, cfg.latent_dim))).unsqueeze(1) + model.pos
    assert torch.allclose(model.head(model.decoder(tokens)), a, atol=1e-6)


def test_training_noise_is_the_reparameterization_draw():
    cfg = layout_config("teleop", **SMALL, dropout=0.0)
    model = CRPModel(cfg).train()
    obs, action = torch.randn(4, cfg.H, cfg.obs_dim), torch.randn(4, cfg.K, cfg.act_dim)
    noise = torch.randn(4, cfg.latent_dim)
    a, b = model(obs, action, noise), model(obs, action, noise)
    assert torch.equal(a.chunk, b.chunk)  # same draw, same output
    c = model(obs, action, torch.zeros_like(noise))
    assert not torch.allclose(a.chunk, c.chunk)
    # noise 0 means style = mu: the eval-mode posterior path gives the same chunk.
    assert torch.allclose(c.chunk, model.eval()(obs, action).chunk, atol=1e-6)
    with pytest.raises(ValueError, match="noise has shape"):
        model.train()(obs, action, torch.zeros(4, cfg.latent_dim + 1))


def test_bad_shapes_name_what_was_expected():
    cfg = layout_config("teleop_no_current", **SMALL)
    model = CRPModel(cfg)
    with pytest.raises(ValueError, match=rf"expected \(B, 10, {cfg.obs_dim}\)"):
        model(torch.zeros(1, cfg.H, cfg.obs_dim + 1))
    with pytest.raises(ValueError, match="action has shape"):
        model(torch.zeros(1, cfg.H, cfg.obs_dim), torch.zeros(1, cfg.K - 1, cfg.act_dim))


def test_kl_divergence_matches_the_closed_form():
    mu = torch.tensor([[0.5, -1.0], [0.0, 2.0]])
    logvar = torch.tensor([[0.0, math.log(4.0)], [math.log(0.25), 0.0]])
    # per dim: 0.5 * (sigma^2 + mu^2 - 1 - log sigma^2)
    row0 = 0.5 * (1 + 0.25 - 1 - 0) + 0.5 * (4 + 1 - 1 - math.log(4.0))
    row1 = 0.5 * (0.25 + 0 - 1 - math.log(0.25)) + 0.5 * (1 + 4 - 1 - 0)
    assert kl_divergence(mu, logvar).item() == pytest.approx((row0 + row1) / 2, rel=1e-6)
    assert kl_divergence(torch.zeros(3, 5), torch.zeros(3, 5)).item() == 0.0


def test_config_validation_and_round_trip():
    cfg = layout_config("policy", **SMALL)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(CheckpointError, match="unknown keys"):
        ModelConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="not divisible"):
        ModelConfig(obs_dim=4, act_dim=2, n_current=2, d_model=10, n_heads=4)
    with pytest.raises(ValueError, match="odd"):
        ModelConfig(obs_dim=4, act_dim=2, n_current=2, conv_kernel=4)
    with pytest.raises(ValueError, match="n_current"):
        ModelConfig(obs_dim=4, act_dim=2, n_current=0)


def test_fast_dropout_drops_p_and_keeps_the_expectation():
    torch.manual_seed(0)
    x = torch.rand(200_000) + 0.5
    y = fast_dropout(x, 0.1)
    dropped = y == 0
    assert abs(dropped.float().mean().item() - 0.1) < 0.005
    p_q = round(0.1 * 2**16) / 2**16
    assert torch.allclose(y[~dropped], x[~dropped] / (1 - p_q))
    assert abs(y.mean().item() - x.mean().item()) < 0.01
    assert fast_dropout(x, 0.0) is x
    # fresh masks per call, reproducible from torch's global generator
    torch.manual_seed(3)
    a, b = fast_dropout(x[:1000], 0.5), fast_dropout(x[:1000], 0.5)
    torch.manual_seed(3)
    assert not torch.equal(a, b) and torch.equal(a, fast_dropout(x[:1000], 0.5))
    # every element of an odd-sized tensor gets its own mask bit (the tail past the last 4 too)
    odd = fast_dropout(torch.ones(3, 7, 5), 0.5)
    assert odd.shape == (3, 7, 5) and 0 < (odd == 0).sum() < odd.numel()


def test_dropout_keep_mask_is_zero_one_with_the_quantized_rate():
    torch.manual_seed(0)
    keep, scale = dropout_keep_mask((50, 40, 100), 0.1, torch.device("cpu"))
    assert keep.shape == (50, 40, 100) and keep.dtype == torch.float32
    assert set(keep.unique().tolist()) == {0.0, 1.0}
    p_q = round(0.1 * 2**16) / 2**16
    assert abs((1 - keep.mean().item()) - p_q) < 0.005
    assert scale == pytest.approx(1 / (1 - p_q), rel=1e-12)
    all_kept, one = dropout_keep_mask((7, 3), 0.0, torch.device("cpu"))
    assert bool((all_kept == 1).all()) and one == 1.0


def _masks_from(seed: int, record: list):
    """A stand-in for `dropout_keep_mask` with seeded Bernoulli masks; records what it hands out."""
    g = torch.Generator().manual_seed(seed)

    def keep_mask(shape, p, device):
        keep = (torch.rand(shape, generator=g) >= p).float()
        record.append((keep.clone(), 1 / (1 - p)))
        return keep, 1 / (1 - p)

    return keep_mask


def _reference_layer(layer, x, masks):
    """torch's post-norm ReLU encoder layer in plain autograd ops, dropping with the recorded masks."""
    attn = layer.self_attn
    B, T, d = x.shape
    h = attn.num_heads
    (ma, sa), (m1, s1), (mf, sf), (m2, s2) = masks
    ma, m1, mf, m2 = ma.view(B, h, T, T), m1.view(B, T, d), mf.view(B, T, -1), m2.view(B, T, d)
    q, k, v = nn_linear(x, attn.in_proj_weight, attn.in_proj_bias).chunk(3, dim=-1)
    q, k, v = (t.reshape(B, T, h, d // h).transpose(1, 2) for t in (q, k, v))
    w = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(d // h), dim=-1) * ma * sa
    y = attn.out_proj((w @ v).transpose(1, 2).reshape(B, T, d))
    x = layer.norm1(x + y * m1 * s1)
    f = layer.linear2(torch.relu(layer.linear1(x)) * mf * sf)
    return layer.norm2(x + f * m2 * s2)


def nn_linear(x, w, b):
    return x @ w.T + b


def test_fast_dropout_layer_matches_plain_autograd_with_the_same_masks(monkeypatch):
    torch.manual_seed(0)
    layer = FastDropoutEncoderLayer(16, 4, dim_feedforward=32, dropout=0.3, batch_first=True).train()
    assert layer._fast_train(None, None)  # the fused training path is the one under test
    record: list = []
    monkeypatch.setattr(crp.model, "dropout_keep_mask", _masks_from(1, record))
    x = torch.randn(3, 10, 16)
    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    a = layer(xa)
    assert len(record) == 4 and all((m == 0).any() for m, _ in record)  # four dropouts, each dropping
    b = _reference_layer(layer, xb, record)
    assert torch.allclose(a, b, atol=1e-5)
    w = torch.randn_like(a)
    grads_a = torch.autograd.grad((a * w).sum(), [xa, *layer.parameters()])
    grads_b = torch.autograd.grad((b * w).sum(), [xb, *layer.parameters()])
    names = ["input"] + [n for n, _ in layer.named_parameters()]
    for name, ga, gb in zip(names, grads_a, grads_b, strict=True):
        assert torch.allclose(ga, gb, atol=1e-5), name


def test_fused_blocks_pass_gradcheck():
    g = torch.Generator().manual_seed(0)

    def rand(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64).requires_grad_()

    def mask(*shape):
        return (torch.rand(*shape, generator=g) > 0.3).double()

    B, T, d, h, ff = 2, 5, 8, 2, 12
    x = rand(B * T, d)
    attn = (rand(3 * d, d), rand(3 * d), rand(d, d), rand(d))
    w_mask, keep1 = mask(B * h, T, T) * 1.25, mask(B * T, d)

    def attention(x, *params):
        return crp.model._AttentionBlock.apply(x, *params, w_mask, keep1, 1.25, B, T, h)

    assert torch.autograd.gradcheck(attention, (x, *attn))
    ffn = (rand(ff, d), rand(ff), rand(d, ff), rand(d))
    keep, keep2 = mask(B * T, ff), mask(B * T, d)

    def feed_forward(x, *params):
        return crp.model._FeedForwardBlock.apply(x, *params, keep, 1.5, keep2, 1.25)

    assert torch.autograd.gradcheck(feed_forward, (x, *ffn))


def test_fast_dropout_layer_is_torchs_layer_apart_from_the_masks(monkeypatch):
    torch.manual_seed(0)
    ours = FastDropoutEncoderLayer(16, 4, dim_feedforward=32, dropout=0.1, batch_first=True)
    ref = torch.nn.TransformerEncoderLayer(16, 4, dim_feedforward=32, dropout=0.0, batch_first=True)
    ref.load_state_dict(ours.state_dict())  # same parameter names and shapes
    x = torch.randn(3, 10, 16)
    assert ours.train()._fast_train(None, None)
    # masks off (keep everything, scale 1): the math must agree
    monkeypatch.setattr(crp.model, "dropout_keep_mask", lambda shape, p, device: (torch.ones(shape), 1.0))
    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    a, b = ours.train()(xa), ref.train()(xb)
    assert torch.allclose(a, b, atol=1e-5)
    a.pow(2).sum().backward()
    b.pow(2).sum().backward()
    assert torch.allclose(xa.grad, xb.grad, atol=1e-5)
    for (name, pa), pb in zip(ours.named_parameters(), ref.parameters(), strict=True):
        assert torch.allclose(pa.grad, pb.grad, atol=1e-5), name
    monkeypatch.undo()
    # with masks, training outputs vary; eval is torch's deterministic layer
    assert not torch.allclose(ours.train()(x), ours(x))
    assert torch.allclose(ours.eval()(x), ref.eval()(x), atol=1e-5)
