"""The ACT-style CRP predictor (paper appendix "Model Architecture").

One `CRPModel` serves every observation layout; the layout only changes
`obs_dim`, `act_dim` and whether the auxiliary current head exists.

    obs (B, H, D) --conv1d x3 + ReLU--> mean over time --Linear+LayerNorm--> z_t (B, F)
    training only: (action chunk (B, K, A), z_t) --MLP--> mu, logvar (B, L); z_style = mu + sigma * eta
    inference:     z_style = 0
    tokens (B, K, d) = W_z z_t + W_s z_style + pos_k --TransformerEncoder--> Linear --> chunk (B, K, A)
    training only: z_t --MLP--> smoothed current (B, n_current)

All tensors are in the normalized [-1, 1] space of `crp.data.Normalization`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn

from crp.errors import CheckpointError

_DROP_BITS = 16  # resolution of `dropout_keep_mask`'s drop probability: multiples of 2**-16


def dropout_keep_mask(shape: tuple[int, ...], p: float, device: torch.device) -> tuple[torch.Tensor, float]:
    """A float32 dropout keep-mask of `shape` (1 keep, 0 drop) and the scale 1 / (1 - p_q) of kept values.

    The mask compares 16-bit integers, four cut from each full-range 64-bit draw of torch's global
    generator (CPU `bernoulli_` draws one per element and cost ~15 % of a training step), so the drop
    probability is p_q = `p` rounded to a multiple of 2**-16 (0.1 -> 0.1000061). The comparison
    writes float32 directly: on CPU a bool result and its conversion take ~2x as long.
    """
    n = math.prod(shape)
    thr = round(p * (1 << _DROP_BITS))
    raw = torch.empty((n + 3) // 4, dtype=torch.int64, device=device).random_(-(2**63), None)
    bits = raw.view(torch.int16)[:n].view(shape)  # uniform over all of int16
    keep = torch.ge(bits, thr - (1 << (_DROP_BITS - 1)), out=torch.empty(shape, device=device))
    return keep, (1 << _DROP_BITS) / ((1 << _DROP_BITS) - thr)


def fast_dropout(x: torch.Tensor, p: float) -> torch.Tensor:
    """Inverted dropout with `dropout_keep_mask`'s cheaper mask (training only).

    Not bit-identical to `torch.nn.functional.dropout`: the drop probability is `p` rounded to a
    multiple of 2**-16 and the kept values are scaled by 1 / (1 - that probability), so the
    expectation is still `x`.
    """
    if p <= 0.0:
        return x
    keep, scale = dropout_keep_mask(tuple(x.shape), p, x.device)
    return x * keep.to(x.dtype).mul_(scale)


class _AttentionBlock(torch.autograd.Function):
    """x + dropout1(self_attention(x)) on rows x (B * T, d), forward and backward written out.

    Self-attention as `nn.MultiheadAttention` computes it (packed in-projection, h heads, softmax of
    scaled scores, dropout on the weights, out-projection); `w_mask` (B * h, T, T) is the weights'
    dropout mask already scaled (0 or 1 / (1 - p)), `keep` (B * T, d) the residual branch's (0 or 1)
    with its `scale`. One autograd node instead of dozens, one layout copy each way for q, k, v, and
    the softmax backward in three ops (torch's softmax kernel is ~2x slower on rows of K entries).
    """

    @staticmethod
    def forward(ctx, x, w_in, b_in, w_out, b_out, w_mask, keep, scale, B: int, T: int, h: int):
        d = x.shape[1]
        dh = d // h
        c = dh**-0.5
        qkv = torch.addmm(b_in, x, w_in.t())  # (B * T, 3d), columns (q | k | v) x heads x dh
        p = qkv.view(B, T, 3, h, dh).permute(2, 0, 3, 1, 4).contiguous().view(3, B * h, T, dh)
        q, k, v = p.unbind(0)
        e = torch.bmm(q, k.transpose(1, 2))
        e = (e - e.amax(dim=-1, keepdim=True)).mul_(c).exp_()
        soft = e.div_(e.sum(dim=-1, keepdim=True))  # softmax(c * q k^T)
        w = soft * w_mask
        o = torch.bmm(w, v).view(B, h, T, dh).transpose(1, 2).reshape(B * T, d)
        a = torch.addmm(b_out, o, w_out.t())
        ctx.save_for_backward(x, w_in, w_out, p, soft, w, o, keep)
        ctx.dims = (B, T, h, c, scale)
        return torch.addcmul(x, a, keep, value=scale)

    @staticmethod
    def backward(ctx, g):
        x, w_in, w_out, p, soft, w, o, keep = ctx.saved_tensors
        B, T, h, c, scale = ctx.dims
        d = x.shape[1]
        dh = d // h
        q, k, v = p.unbind(0)
        ga = torch.mul(g, keep).mul_(scale)  # d loss / d out-projection output
        g_w_out, g_b_out = ga.t().mm(o), ga.sum(dim=0)
        go = ga.mm(w_out).view(B, T, h, dh).transpose(1, 2).reshape(B * h, T, dh)
        gp = torch.empty_like(p)  # (3, B * h, T, dh): d loss / d q, k, v
        torch.bmm(w.transpose(1, 2), go, out=gp[2])
        t = torch.bmm(go, v.transpose(1, 2)).mul_(w)  # (d loss / d w) * w = (.. / d soft) * soft
        gs = torch.addcmul(t, soft, t.sum(dim=-1, keepdim=True), value=-1.0).mul_(c)  # d / d (q k^T)
        torch.bmm(gs, k, out=gp[0])
        torch.bmm(gs.transpose(1, 2), q, out=gp[1])
        gqkv = gp.view(3, B, h, T, dh).permute(1, 3, 0, 2, 4).reshape(B * T, 3 * d)
        g_w_in, g_b_in = gqkv.t().mm(x), gqkv.sum(dim=0)
        gx = torch.addmm(g, gqkv, w_in)
        return gx, g_w_in, g_b_in, g_w_out, g_b_out, None, None, None, None, None, None


class _FeedForwardBlock(torch.autograd.Function):
    """x + dropout2(linear2(dropout(relu(linear1(x))))) on rows x (N, d), forward and backward written out.

    `keep` (N, ff) and `keep2` (N, d) are 0/1 masks with their 1 / (1 - p) scales; the hidden
    dropout's scale rides on linear2's product (addmm alpha), the ReLU and its mask are applied in
    place, and the backward needs no mask for them: relu(h) * keep > 0 exactly where both pass.
    """

    @staticmethod
    def forward(ctx, x, w1, b1, w2, b2, keep, scale, keep2, scale2):
        y = torch.addmm(b1, x, w1.t()).clamp_min_(0.0).mul_(keep)
        z = torch.addmm(b2, y, w2.t(), alpha=scale)
        ctx.save_for_backward(x, w1, w2, y, keep2)
        ctx.scales = (scale, scale2)
        return torch.addcmul(x, z, keep2, value=scale2)

    @staticmethod
    def backward(ctx, g):
        x, w1, w2, y, keep2 = ctx.saved_tensors
        scale, scale2 = ctx.scales
        gz = torch.mul(g, keep2).mul_(scale2)  # d loss / d linear2 output
        g_b2 = gz.sum(dim=0)
        gz.mul_(scale)  # the hidden dropout's scale, for both of linear2's other gradients
        g_w2 = gz.t().mm(y)
        gh = torch.ops.aten.threshold_backward(gz.mm(w2), y, 0.0)
        g_w1, g_b1 = gh.t().mm(x), gh.sum(dim=0)
        gx = torch.addmm(g, gh, w1)
        return gx, g_w1, g_b1, g_w2, g_b2, None, None, None, None


class FastDropoutEncoderLayer(nn.TransformerEncoderLayer):
    """`nn.TransformerEncoderLayer` (same parameters and names) with a cheaper training forward.

    Training with dropout > 0 and no masks runs the same math as torch's post-norm ReLU layer,
    with `dropout_keep_mask` masks for its four dropouts (attention weights, feed-forward, both
    residual branches), as two hand-fused blocks (`_AttentionBlock`, `_FeedForwardBlock`) around
    the two LayerNorms. Eval, tracing, masks and other configurations use torch's layer (and its
    fast path) as is.
    """

    def _fast_train(self, src_mask, src_key_padding_mask, is_causal=False) -> bool:
        return (
            self.training
            and not is_causal
            and self.dropout1.p > 0.0
            and src_mask is None
            and src_key_padding_mask is None
            and not self.norm_first
            and self.activation is nn.functional.relu
            and self.self_attn.batch_first
            and self.self_attn._qkv_same_embed_dim
            and self.self_attn.in_proj_bias is not None
            and self.linear1.bias is not None
        )

    def forward(self, src, src_mask=None, src_key_padding_mask=None, is_causal=False):
        if not self._fast_train(src_mask, src_key_padding_mask, is_causal):
            return super().forward(src, src_mask, src_key_padding_mask, is_causal)
        attn = self.self_attn
        B, T, d = src.shape
        h, dev = attn.num_heads, src.device
        # masks drawn in the order torch's layer applies them
        w_keep, w_scale = dropout_keep_mask((B * h, T, T), attn.dropout, dev)
        keep1, scale1 = dropout_keep_mask((B * T, d), self.dropout1.p, dev)
        x = _AttentionBlock.apply(
            src.reshape(B * T, d),
            attn.in_proj_weight,
            attn.in_proj_bias,
            attn.out_proj.weight,
            attn.out_proj.bias,
            w_keep.mul_(w_scale),
            keep1,
            scale1,
            B,
            T,
            h,
        )
        x = self.norm1(x)
        keep, scale = dropout_keep_mask((B * T, self.linear1.out_features), self.dropout.p, dev)
        keep2, scale2 = dropout_keep_mask((B * T, d), self.dropout2.p, dev)
        x = _FeedForwardBlock.apply(
            x,
            self.linear1.weight,
            self.linear1.bias,
            self.linear2.weight,
            self.linear2.bias,
            keep,
            scale,
            keep2,
            scale2,
        )
        return self.norm2(x).view(B, T, d)


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the CRP predictor. Defaults are the paper's hyperparameter table.

    obs_dim:    D, features per observation frame (layout dependent)
    act_dim:    A, features per action frame (hand joints, plus the wrist for policy layouts)
    n_current:  current channels predicted by the auxiliary head (the hand's joint count)
    use_current_head: build the auxiliary current head (layouts that observe current)
    """

    obs_dim: int
    act_dim: int
    n_current: int
    H: int = 10
    K: int = 10
    feature_dim: int = 64
    conv_channels: int = 64
    conv_kernel: int = 3
    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    ff_dim: int = 512  # 4 * d_model; torch's default 2048 would push a checkpoint near 10 MB
    dropout: float = 0.1
    latent_dim: int = 32
    action_hidden: int = 256
    current_hidden: int = 64
    use_current_head: bool = True

    def __post_init__(self) -> None:
        for key in ("obs_dim", "act_dim", "H", "K", "feature_dim", "conv_channels", "d_model"):
            if getattr(self, key) < 1:
                raise ValueError(f"ModelConfig.{key} must be >= 1, got {getattr(self, key)}")
        for key in ("n_layers", "n_heads", "latent_dim", "ff_dim", "action_hidden", "current_hidden"):
            if getattr(self, key) < 1:
                raise ValueError(f"ModelConfig.{key} must be >= 1, got {getattr(self, key)}")
        if self.d_model % self.n_heads:
            raise ValueError(
                f"ModelConfig: d_model {self.d_model} is not divisible by n_heads {self.n_heads}"
            )
        if self.conv_kernel < 1 or self.conv_kernel % 2 == 0:
            raise ValueError(
                f"ModelConfig.conv_kernel must be odd (same-length conv), got {self.conv_kernel}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ModelConfig.dropout must be in [0, 1), got {self.dropout}")
        if self.use_current_head and self.n_current < 1:
            raise ValueError("ModelConfig: use_current_head needs n_current >= 1")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise CheckpointError(f"model config has unknown keys {unknown}; known: {sorted(known)}")
        return cls(**d)


class CRPOutput(NamedTuple):
    """What `CRPModel.forward` returns (normalized units).

    chunk:        (B, K, A) predicted CRP chunk for times t .. t+K-1
    mu, logvar:   (B, L) posterior of the style latent; None when no action was given
    current_pred: (B, n_current) smoothed-current prediction; None without the current head
    """

    chunk: torch.Tensor
    mu: torch.Tensor | None
    logvar: torch.Tensor | None
    current_pred: torch.Tensor | None


class ObservationEncoder(nn.Module):
    """(B, H, D) window -> (B, F) feature z_t: three conv blocks, mean over time, projection, LayerNorm."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c, k = cfg.conv_channels, cfg.conv_kernel
        layers: list[nn.Module] = []
        in_ch = cfg.obs_dim
        for _ in range(3):
            layers += [nn.Conv1d(in_ch, c, k, padding=k // 2), nn.ReLU()]
            in_ch = c
        self.conv = nn.Sequential(*layers)
        self.proj = nn.Linear(c, cfg.feature_dim)
        self.norm = nn.LayerNorm(cfg.feature_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h = self.conv(obs.transpose(1, 2))  # channels first: (B, D, H) -> (B, C, H)
        return self.norm(self.proj(h.mean(dim=2)))


class ActionEncoder(nn.Module):
    """(action chunk (B, K, A), z_t (B, F)) -> mu, logvar (B, L). Training only."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(cfg.K * cfg.act_dim + cfg.feature_dim, cfg.action_hidden),
            nn.ReLU(),
            nn.Linear(cfg.action_hidden, cfg.action_hidden),
            nn.ReLU(),
            nn.Linear(cfg.action_hidden, 2 * cfg.latent_dim),
        )

    def forward(self, action: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        stats = self.net(torch.cat([action.flatten(1), z], dim=1))
        mu, logvar = stats.chunk(2, dim=1)
        return mu, logvar


class CRPModel(nn.Module):
    """ACT-style CRP predictor. See the module docstring for the data flow."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.obs_encoder = ObservationEncoder(cfg)
        self.action_encoder = ActionEncoder(cfg)
        self.z_proj = nn.Linear(cfg.feature_dim, cfg.d_model)
        self.style_proj = nn.Linear(cfg.latent_dim, cfg.d_model)
        self.pos = nn.Parameter(torch.randn(cfg.K, cfg.d_model) * 0.02)
        layer = FastDropoutEncoderLayer(
            cfg.d_model,
            cfg.n_heads,
            dim_feedforward=cfg.ff_dim,
            dropout=cfg.dropout,
            batch_first=True,
        )
        # enable_nested_tensor only pays off with padding masks, which we never use.
        self.decoder = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.head = nn.Linear(cfg.d_model, cfg.act_dim)
        self.current_head = (
            nn.Sequential(
                nn.Linear(cfg.feature_dim, cfg.current_hidden),
                nn.ReLU(),
                nn.Linear(cfg.current_hidden, cfg.n_current),
            )
            if cfg.use_current_head
            else None
        )

    def forward(
        self, obs: torch.Tensor, action: torch.Tensor | None = None, noise: torch.Tensor | None = None
    ) -> CRPOutput:
        """obs (B, H, D); action (B, K, A) future chunk for the training posterior, or None (latent 0).

        noise (B, L): the reparameterization draw eta for training; None draws it from torch's
        global RNG. Training passes it so that every torchrun rank uses the draws a single process
        would have used for the same samples.
        """
        cfg = self.cfg
        tracing = torch.jit.is_tracing()  # the runtime policy traces this path; shapes are fixed then
        if not tracing and (obs.dim() != 3 or obs.shape[1:] != (cfg.H, cfg.obs_dim)):
            raise ValueError(
                f"CRPModel: obs has shape {tuple(obs.shape)}, expected (B, {cfg.H}, {cfg.obs_dim})"
            )
        z = self.obs_encoder(obs)
        if action is not None:
            if not tracing and action.shape != (obs.shape[0], cfg.K, cfg.act_dim):
                raise ValueError(
                    f"CRPModel: action has shape {tuple(action.shape)}, "
                    f"expected ({obs.shape[0]}, {cfg.K}, {cfg.act_dim})"
                )
            mu, logvar = self.action_encoder(action, z)
            if self.training:
                if noise is None:
                    noise = torch.randn_like(mu)
                elif not tracing and noise.shape != mu.shape:
                    raise ValueError(
                        f"CRPModel: noise has shape {tuple(noise.shape)}, expected {tuple(mu.shape)}"
                    )
                style = mu + torch.exp(0.5 * logvar) * noise
            else:
                style = mu
            style_tok = self.style_proj(style)
        else:
            mu = logvar = None
            # Latent zero at inference: style_proj(0) is its bias.
            style_tok = self.style_proj.bias.expand(obs.shape[0], -1)
        tokens = (self.z_proj(z) + style_tok).unsqueeze(1) + self.pos  # (B, K, d)
        chunk = self.head(self.decoder(tokens))
        current_pred = self.current_head(z) if self.current_head is not None else None
        return CRPOutput(chunk, mu, logvar, current_pred)


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, sigma^2) || N(0, I)) summed over latent dims, mean over the batch (paper eq. app_kl)."""
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(dim=1).mean()


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
