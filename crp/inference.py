"""The CRP model's batch-1 inference forward, rearranged for the runtime policy's latency budget.

`FirstRows(model, rows)` maps one observation window (1, H, D) to the first `rows` frames of the
predicted chunk, (rows, A), with the style latent at zero: `model(obs).chunk[0, :rows]` in exact
arithmetic, with other float32 rounding (tests/test_policy.py holds the policy's output to the
reference within 1e-5). Execution aggregation over M predictions reads only entries 0..M-1 of a
chunk, so the policy asks for rows = M and never computes the rest.

At batch 1 on a CPU the network is a few dozen small matrix products plus a fixed cost of a
microsecond or two per tensor op, so this saves products and ops, never precision:
- each convolution is one product over the window's shifted copies (`unfold`; torch's conv1d
  takes a slow path for a 10-frame sequence, ~3x this);
- every token entering the first layer is the same vector c plus its learned position, so the
  first in-projection is c's row plus a precomputed pos W^T + b, one row instead of K;
- the last layer computes queries, attention, feed-forward and head for the `rows` output
  tokens only (keys and values still come from all K);
- the residual adds ride on the products: the rows carry the next residual branch's output
  bias (folded into the preceding LayerNorm's bias, or the positions), the products that read
  them subtract it through their own bias, and the branch's product accumulates onto the rows;
- weights are stored transposed and contiguous, the 1/sqrt(d_head) scale folded into the
  query projection.
It covers the post-norm ReLU encoder layers `CRPModel` builds and raises PolicyError otherwise.
"""

from __future__ import annotations

import torch
from torch import nn

from crp.errors import PolicyError
from crp.model import CRPModel


def _t(w: torch.Tensor) -> torch.Tensor:
    """A weight (out, in) as a contiguous (in, out) copy: x @ _t(w) = x w^T."""
    return w.detach().t().contiguous()


def _c(b: torch.Tensor) -> torch.Tensor:
    return b.detach().clone()


class _Layer(nn.Module):
    """One post-norm encoder layer on rows that carry `carry` (d,) on top of their value.

    carry:     the bias added to this layer's input rows (this layer's out-projection bias)
    out_carry: the bias its output rows should carry (the next layer's out-projection bias, or 0)
    """

    def __init__(self, layer: nn.TransformerEncoderLayer, out_carry: torch.Tensor) -> None:
        super().__init__()
        attn = layer.self_attn
        if (
            layer.norm_first
            or layer.activation is not nn.functional.relu
            or attn.in_proj_weight is None
            or attn.in_proj_bias is None
            or attn.bias_k is not None
            or not attn.batch_first
            or any(
                m.bias is None
                for m in (attn.out_proj, layer.linear1, layer.linear2, layer.norm1, layer.norm2)
            )
        ):
            raise PolicyError("FirstRows covers post-norm ReLU layers with a packed in-projection only")
        d, h = attn.embed_dim, attn.num_heads
        self.d, self.h, self.dh = d, h, d // h
        scale = torch.ones(3 * d)
        scale[:d] = self.dh**-0.5  # the attention scale, folded into the query projection
        w_in = attn.in_proj_weight.detach() * scale[:, None]
        b_in = attn.in_proj_bias.detach() * scale
        self.carry = _c(attn.out_proj.bias)
        b2 = _c(layer.linear2.bias)
        self.register_buffer("w_in", _t(w_in))  # (d, 3d): columns q | k | v
        self.register_buffer("b_in", b_in - self.carry @ self.w_in)  # for rows that carry `carry`
        self.register_buffer("w_q", self.w_in[:, :d].contiguous())  # the last layer's split
        self.register_buffer("w_kv", self.w_in[:, d:].contiguous())
        self.register_buffer("w_out", _t(attn.out_proj.weight))
        self.register_buffer("w1", _t(layer.linear1.weight))
        self.register_buffer("b1", _c(layer.linear1.bias) - b2 @ self.w1)  # rows after norm1 carry b2
        self.register_buffer("w2", _t(layer.linear2.weight))
        self.register_buffer("norm1_w", _c(layer.norm1.weight))
        self.register_buffer("norm1_b", _c(layer.norm1.bias) + b2)
        self.register_buffer("norm2_w", _c(layer.norm2.weight))
        self.register_buffer("norm2_b", _c(layer.norm2.bias) + out_carry)
        self.eps1, self.eps2 = layer.norm1.eps, layer.norm2.eps

    def _attend(self, x: torch.Tensor, q: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
        """Rows x (R, d) + self-attention of scaled queries q (R, d) over keys and values
        kv (2, h, T, dh), then the rest of the layer -> (R, d)."""
        d = self.d
        qh = q.view(-1, self.h, self.dh).transpose(0, 1)  # (h, R, dh)
        w = torch.softmax(torch.bmm(qh, kv[0].transpose(1, 2)), dim=-1)
        o = torch.bmm(w, kv[1]).transpose(0, 1).reshape(-1, d)
        x = nn.functional.layer_norm(
            torch.addmm(x, o, self.w_out), (d,), self.norm1_w, self.norm1_b, self.eps1
        )
        f = torch.addmm(self.b1, x, self.w1).relu_()
        return nn.functional.layer_norm(
            torch.addmm(x, f, self.w2), (d,), self.norm2_w, self.norm2_b, self.eps2
        )

    def _heads(self, kv: torch.Tensor) -> torch.Tensor:
        """(T, 2d) keys | values -> (2, h, T, dh)."""
        return kv.view(kv.shape[0], 2, self.h, self.dh).permute(1, 2, 0, 3)

    def forward(self, x: torch.Tensor, qkv: torch.Tensor) -> torch.Tensor:
        """Rows x (T, d) with their in-projection qkv (T, 3d) -> (T, d)."""
        d = self.d
        return self._attend(x, qkv[:, :d], self._heads(qkv[:, d:]))

    def first_rows(self, x: torch.Tensor, rows: int) -> torch.Tensor:
        """The output for the first `rows` of x (T, d) only; keys and values from all of x."""
        d = self.d
        q = torch.addmm(self.b_in[:d], x[:rows], self.w_q)
        kv = torch.addmm(self.b_in[d:], x, self.w_kv)
        return self._attend(x[:rows], q, self._heads(kv))


class FirstRows(nn.Module):
    """obs (1, H, D) -> (rows, A): the first `rows` frames of `model`'s chunk at latent zero (eval)."""

    def __init__(self, model: CRPModel, rows: int) -> None:
        super().__init__()
        cfg = model.cfg
        if not 1 <= rows <= cfg.K:
            raise PolicyError(f"FirstRows: rows must be in 1..K={cfg.K}, got {rows}")
        if model.decoder.norm is not None:
            raise PolicyError("FirstRows covers an encoder without a final norm only")
        self.rows, self.k = rows, cfg.conv_kernel
        enc = model.obs_encoder
        convs = [m for m in enc.conv if isinstance(m, nn.Conv1d)]
        self.n_conv = len(convs)
        for i, conv in enumerate(convs):
            # (C, D_in, k) -> (D_in * k, C), rows in the order of an unfolded window's columns
            self.register_buffer(
                f"conv_w{i}", conv.weight.detach().reshape(conv.out_channels, -1).t().contiguous()
            )
            self.register_buffer(f"conv_b{i}", _c(conv.bias))
        self.register_buffer("proj_w", _t(enc.proj.weight))
        self.register_buffer("proj_b", _c(enc.proj.bias))
        self.register_buffer("ln_w", _c(enc.norm.weight))
        self.register_buffer("ln_b", _c(enc.norm.bias))
        self.ln_eps, self.F = enc.norm.eps, cfg.feature_dim
        self.register_buffer("z_w", _t(model.z_proj.weight))
        # latent zero: style_proj(0) is its bias, which joins z_proj's
        self.register_buffer("z_b", _c(model.z_proj.bias) + _c(model.style_proj.bias))
        torch_layers = list(model.decoder.layers)
        carries = [_c(layer.self_attn.out_proj.bias) for layer in torch_layers[1:]]
        carries.append(torch.zeros(cfg.d_model))  # the head reads plain rows
        self.layers = nn.ModuleList(_Layer(layer, c) for layer, c in zip(torch_layers, carries))
        first = self.layers[0]
        pos = model.pos.detach()
        # layer 0's in-projection of c + pos is c's row + pos W^T + b (b for plain rows)
        self.register_buffer("pos_qkv", pos @ first.w_in + first.b_in + first.carry @ first.w_in)
        self.register_buffer("pos_carry", pos + first.carry)  # layer 0's rows carry its bias too
        self.register_buffer("head_w", _t(model.head.weight))
        self.register_buffer("head_b", _c(model.head.bias))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs[0]  # (H, D)
        p = self.k // 2
        for i in range(self.n_conv):
            cols = nn.functional.pad(x, (0, 0, p, p)).unfold(0, self.k, 1)  # (H, C_in, k)
            x = torch.addmm(
                getattr(self, f"conv_b{i}"), cols.reshape(x.shape[0], -1), getattr(self, f"conv_w{i}")
            )
            x = x.relu_()
        z = torch.addmm(self.proj_b, x.mean(dim=0, keepdim=True), self.proj_w)
        z = nn.functional.layer_norm(z, (self.F,), self.ln_w, self.ln_b, self.ln_eps)
        c = torch.addmm(self.z_b, z, self.z_w)  # (1, d): every token before its position
        x = c + self.pos_carry  # (K, d)
        qkv = self.pos_qkv + c @ self.layers[0].w_in  # c's row broadcast over the K rows
        for layer in self.layers[:-1]:
            if qkv is None:
                qkv = torch.addmm(layer.b_in, x, layer.w_in)
            x = layer(x, qkv)
            qkv = None
        last = self.layers[-1]
        if qkv is None:
            x = last.first_rows(x, self.rows)
        else:  # a one-layer model: layer 0's in-projection is at hand
            x = last(x, qkv)[: self.rows]
        return torch.addmm(self.head_b, x, self.head_w)
