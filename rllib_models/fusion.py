"""Fusion of the reward features z_rew [B, d] and the LLE features z_lle [B, d] (paper §3.3,
its fusion ablation; docs/design.md §4).

Every fusion maps f_cat = [z_rew ; z_lle] in R^{2d} (reward features at indices 0..d-1, LLE
features at d..2d-1) to a representation of the same width 2d, so the actor and critic heads
are identical across the ablation and the comparison differs in the fusion alone.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

FUSIONS = ("self_attention", "concat", "mlp", "scalar_gate")


class SelfAttentionFusion(nn.Module):
    """One scaled-dot-product self-attention layer over feature tokens, with a residual.

    Each group of ``token_size`` adjacent features is a token (token_size = 1 gives the
    paper's 2d scalar tokens and its 2d x 2d attention maps):
        token_i = W_in f_i + p_i   (W_in: token_size -> e shared, p_i a learned position)
        f = f_cat + W_out softmax(Q K^T / sqrt(e)) V   reshaped back to [B, 2d].
    On CUDA the attention runs in ``scaled_dot_product_attention``'s fused kernels; on the CPU
    it is written out (two batched matmuls and a softmax): for these shapes SDPA takes its
    math fallback there, whose masked-row handling (isneginf / all / where) made it 1.16x
    slower forward+backward and 1.8x slower without gradients at batch 256 and 32 tokens
    (``benchmarks/attention_kernel.py``).
    """

    def __init__(self, num_features: int, token_size: int = 1, embed_dim: int = 16):
        super().__init__()
        if num_features % token_size:
            raise ValueError(
                f"token_size {token_size} must divide the fused width {num_features}"
            )
        self.token_size = token_size
        self.num_tokens = num_features // token_size
        self.embed_dim = embed_dim
        self.token_in = nn.Linear(token_size, embed_dim)
        self.position = nn.Parameter(torch.randn(self.num_tokens, embed_dim) * 0.02)
        self.qkv = nn.Linear(embed_dim, 3 * embed_dim)
        self.token_out = nn.Linear(embed_dim, token_size)

    def _qkv(self, f_cat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """q / sqrt(e), k, v [B, T, e] each, as three projections of the tokens.

        Two things here only change how the layer is evaluated, not what it computes
        (outputs and gradients agree with the textbook form to float rounding,
        ``tests/test_sac_lle.py``): the 1/sqrt(e) scale is applied to q's weights (e x e)
        instead of to the [B, T, T] scores, and q, k, v come from three matmuls on slices of
        the one ``qkv`` weight instead of one matmul chunked into three, whose backward
        would concatenate the three [B, T, e] gradients again. In the CPU profile the
        division and the concatenation were a fifth of the layer's forward + backward time;
        measured end to end the layer's forward + backward got about 5 % faster
        (docs/throughput.md, "Where SAC-LLE's update time goes").
        """
        tokens = f_cat.view(f_cat.shape[0], self.num_tokens, self.token_size)
        x = self.token_in(tokens) + self.position  # [B, T, e]
        e = self.embed_dim
        weight, bias = self.qkv.weight, self.qkv.bias  # [3e, e], [3e]: rows q, k, v
        scale = 1.0 / math.sqrt(e)
        q = F.linear(x, weight[:e] * scale, bias[:e] * scale)
        k = F.linear(x, weight[e:2 * e], bias[e:2 * e])
        v = F.linear(x, weight[2 * e:], bias[2 * e:])
        return q, k, v

    def forward(self, f_cat: torch.Tensor) -> torch.Tensor:
        """f_cat [B, 2d] -> f [B, 2d]."""
        q, k, v = self._qkv(f_cat)
        if q.is_cuda:  # the fused kernels want [B, heads, T, e]; q is already scaled
            y = F.scaled_dot_product_attention(q[:, None], k[:, None], v[:, None],
                                               scale=1.0)[:, 0]
        else:
            y = self._weights(q, k) @ v  # [B, T, e]
        return f_cat + self.token_out(y).reshape(f_cat.shape[0], -1)

    @staticmethod
    def _weights(q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """softmax(q k^T) [B, T, T] for the scaled q of ``_qkv``."""
        return torch.softmax(q @ k.transpose(-1, -2), dim=-1)

    def attention_weights(self, f_cat: torch.Tensor) -> torch.Tensor:
        """softmax(Q K^T / sqrt(e)) [B, T, T]; each row sums to one."""
        q, k, _ = self._qkv(f_cat)
        return self._weights(q, k)


class ConcatFusion(nn.Module):
    """f = f_cat: the static-concatenation ablation."""

    def forward(self, f_cat: torch.Tensor) -> torch.Tensor:
        return f_cat


class MLPFusion(nn.Module):
    """f = MLP(f_cat): 2d -> hidden -> 2d with ReLU (the 'lightweight MLP' ablation)."""

    def __init__(self, num_features: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(num_features, hidden), nn.ReLU(), nn.Linear(hidden, num_features)
        )

    def forward(self, f_cat: torch.Tensor) -> torch.Tensor:
        return self.net(f_cat)


class ScalarGateFusion(nn.Module):
    """f = [(1 - g) z_rew ; g z_lle] with one learned gate g = sigmoid(a), a init 0."""

    def __init__(self, num_features: int):
        super().__init__()
        self.half = num_features // 2
        self.gate_logit = nn.Parameter(torch.zeros(()))

    @property
    def gate(self) -> torch.Tensor:
        return torch.sigmoid(self.gate_logit)

    def forward(self, f_cat: torch.Tensor) -> torch.Tensor:
        g = self.gate
        return torch.cat([(1 - g) * f_cat[:, : self.half], g * f_cat[:, self.half :]], dim=-1)


def make_fusion(
    kind: str, num_features: int, *, token_size: int = 1, embed_dim: int = 16
) -> nn.Module:
    if kind == "self_attention":
        return SelfAttentionFusion(num_features, token_size=token_size, embed_dim=embed_dim)
    if kind == "concat":
        return ConcatFusion()
    if kind == "mlp":
        return MLPFusion(num_features)
    if kind == "scalar_gate":
        return ScalarGateFusion(num_features)
    raise ValueError(f"unknown fusion {kind!r}; allowed: {', '.join(FUSIONS)}")
