"""
The transformer block, written once for both the cached acting path and the training path.

The two paths differ only in where a layer's keys and values come from and go to. That is the
:class:`KVSource` a block is given: the acting path writes into a preallocated per-env cache
(:class:`~sb3_memo.memory.state.CacheKV`), the training path concatenates onto keys carried in
the autograd graph (:class:`ConcatKV`).
"""

from __future__ import annotations

from typing import Protocol

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_memo.memory.config import MemoConfig


class KVSource(Protocol):
    """Where one layer reads and writes keys and values."""

    def extend(self, k: th.Tensor, v: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Store the new tokens' ``(B, H, q, hd)`` keys/values and return everything to attend to."""
        ...


class ConcatKV:
    """
    Attend to a carried prefix plus the new tokens; remember the new tokens' KV.

    :param prefix_k: ``(B, H, m, hd)`` keys to attend to before the new tokens (or ``None``).
    :param prefix_v: Matching values.
    """

    def __init__(self, prefix_k: th.Tensor | None, prefix_v: th.Tensor | None) -> None:
        self.prefix_k, self.prefix_v = prefix_k, prefix_v
        self.new_k: th.Tensor | None = None
        self.new_v: th.Tensor | None = None

    def extend(self, k: th.Tensor, v: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        self.new_k, self.new_v = k, v
        if self.prefix_k is None or self.prefix_k.shape[2] == 0:
            return k, v
        return th.cat([self.prefix_k, k], dim=2), th.cat([self.prefix_v, v], dim=2)


class RMSNorm(nn.Module):
    """
    Root-mean-square layer norm with a learned gain.

    :param dim: Feature dimension.
    :param eps: Added to the mean square for stability.
    """

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(th.ones(dim))

    def forward(self, x: th.Tensor) -> th.Tensor:
        return F.rms_norm(x, (x.shape[-1],), self.weight, self.eps)


def rope_angles(positions: th.Tensor, head_dim: int, base: float) -> tuple[th.Tensor, th.Tensor]:
    """
    Cos/sin tables for arbitrary per-token positions (Memo positions are not ``arange``).

    Full width, in the layout :func:`apply_rope` uses: ``cos`` repeats each frequency's cosine over both
    halves of a head, ``sin`` holds ``-sin`` on the first half and ``sin`` on the second.

    :param positions: ``(B, T)`` integer positions.
    :param head_dim: Attention head dimension (even).
    :param base: RoPE frequency base.
    :return: ``cos, sin`` of shape ``(B, 1, T, head_dim)``.
    """
    inv_freq, sign = _rope_tables(head_dim, base, positions.device)
    angles = positions.to(th.float32)[:, None, :, None] * inv_freq  # (B, 1, T, hd)
    return angles.cos(), angles.sin() * sign


_ROPE_TABLES: dict[tuple[int, float, th.device], tuple[th.Tensor, th.Tensor]] = {}


def _rope_tables(head_dim: int, base: float, device: th.device) -> tuple[th.Tensor, th.Tensor]:
    # Cached: the acting path computes positions every step and these tables never change.
    key = (head_dim, base, device)
    if key not in _ROPE_TABLES:
        inv_freq = base ** (-th.arange(0, head_dim, 2, device=device, dtype=th.float32) / head_dim)
        sign = th.ones(head_dim, device=device)
        sign[: head_dim // 2] = -1
        _ROPE_TABLES[key] = (th.cat([inv_freq, inv_freq]), sign)
    return _ROPE_TABLES[key]


def _swap_halves(x: th.Tensor) -> th.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return th.cat([x2, x1], dim=-1)


def apply_rope(x: th.Tensor, cos: th.Tensor, sin: th.Tensor) -> th.Tensor:
    """
    Rotate ``(B, H, T, hd)`` queries or keys by their positions (rotate-half convention).

    With the tables of :func:`rope_angles`, ``[x1, x2] -> [x1 cos - x2 sin, x2 cos + x1 sin]``.
    """
    return (x * cos + _swap_halves(x) * sin).to(x.dtype)


def attend(q: th.Tensor, k: th.Tensor, v: th.Tensor, mask: th.Tensor, dropout_p: float = 0.0) -> th.Tensor:
    """
    The one attention function of the package.

    :param q: ``(B, H, q, hd)`` queries.
    :param k: ``(B, H, k, hd)`` keys.
    :param v: ``(B, H, k, hd)`` values.
    :param mask: ``(B, 1, q, k)`` boolean, ``True`` where a query may attend. It encodes causality
        (bottom-right aligned when ``q < k``), padding, memory windows and episode boundaries; every
        query row must allow at least one key.
    :param dropout_p: Attention-weight dropout (training only).
    :return: ``(B, H, q, hd)``.
    """
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout_p)


class CausalSelfAttention(nn.Module):
    """
    The attention weights of a :class:`Block`: multi-head attention with RoPE over a :class:`KVSource`.

    :param config: The memory config.
    """

    def __init__(self, config: MemoConfig) -> None:
        super().__init__()
        self.n_heads, self.head_dim = config.n_heads, config.head_dim
        self.qkv = nn.Linear(config.d_model, 3 * config.d_model, bias=False)
        self.proj = nn.Linear(config.d_model, config.d_model, bias=False)
        self.dropout = config.dropout


class MLP(nn.Module):
    """
    The MLP weights of a :class:`Block`: GELU (tanh approximation), or the LLaMA gated variant
    ``down(gelu(gate(x)) * up(x))``.

    :param config: The memory config.
    """

    def __init__(self, config: MemoConfig) -> None:
        super().__init__()
        self.gated = config.mlp == "gated"
        self.up = nn.Linear(config.d_model, config.d_ff, bias=False)
        self.gate = nn.Linear(config.d_model, config.d_ff, bias=False) if self.gated else None
        self.down = nn.Linear(config.d_ff, config.d_model, bias=False)


class Block(nn.Module):
    """
    Pre-norm transformer block: ``x + attn(norm(x))``, then ``x + mlp(norm(x))``.

    The math is written once, in :meth:`compute`. When gradients are needed (the training path), it
    runs inside :class:`_BlockFunction`, whose backward is written out: at the sizes of RL memories
    on a CPU, the cost is the number of tensor operations, and autograd's generic backward of this
    block takes several times more of them.

    :param config: The memory config.
    """

    def __init__(self, config: MemoConfig) -> None:
        super().__init__()
        self.attn_norm = RMSNorm(config.d_model, config.norm_eps)
        self.attn = CausalSelfAttention(config)
        self.mlp_norm = RMSNorm(config.d_model, config.norm_eps)
        self.mlp = MLP(config)

    def weights(self) -> list[th.Tensor | None]:
        """The block's parameters in :class:`_BlockFunction`'s order (``None`` for an absent gate)."""
        gate = self.mlp.gate.weight if self.mlp.gate is not None else None
        return [
            self.attn_norm.weight,
            self.attn.qkv.weight,
            self.attn.proj.weight,
            self.mlp_norm.weight,
            self.mlp.up.weight,
            gate,
            self.mlp.down.weight,
        ]

    def forward(
        self, x: th.Tensor, cos: th.Tensor, sin: th.Tensor, mask: th.Tensor, kv: KVSource, scale: float = 1.0
    ) -> th.Tensor:
        """
        :param x: ``(B, T, d_model)`` tokens.
        :param cos: RoPE cosines of the tokens' positions (see :func:`rope_angles`).
        :param sin: RoPE sines.
        :param mask: ``(B, 1, T, K)`` boolean attention mask (see :func:`attend`).
        :param kv: Where the layer's keys and values are read and written.
        :param scale: Rescales the residual branches of a block kept under depth dropout.
        :return: ``(B, T, d_model)``.
        """
        dropout = self.attn.dropout if self.training else 0.0
        # The written-out backward calls the CPU attention kernel directly; elsewhere autograd does the work.
        if isinstance(kv, ConcatKV) and th.is_grad_enabled() and dropout == 0.0 and x.device.type == "cpu":
            out, kv.new_k, kv.new_v = _BlockFunction.apply(
                x, cos, sin, mask, kv.prefix_k, kv.prefix_v, self, scale, *self.weights()
            )
            return out
        return self.compute(x, cos, sin, mask, kv, scale, dropout)

    def compute(
        self,
        x: th.Tensor,
        cos: th.Tensor,
        sin: th.Tensor,
        mask: th.Tensor,
        kv: KVSource,
        scale: float = 1.0,
        dropout: float = 0.0,
        saved: dict[str, th.Tensor] | None = None,
    ) -> th.Tensor:
        """
        The block's math, for both paths (see :meth:`forward` for the arguments).

        :param dropout: Dropout on attention weights and both residual branches.
        :param saved: If given, filled with what :class:`_BlockFunction` needs for its backward.
        :return: ``(B, T, d_model)``.
        """
        attn, mlp = self.attn, self.mlp
        B, T, C = x.shape
        h1 = F.rms_norm(x, (C,), self.attn_norm.weight, self.attn_norm.eps)
        qkv = F.linear(h1, attn.qkv.weight).view(B, T, 3, attn.n_heads, attn.head_dim).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(qkv[:2], cos, sin)  # (B, H, T, hd): queries and keys rotated in one go
        v = qkv[2]
        k_all, v_all = kv.extend(k, v)  # (B, H, K, hd)
        if saved is None:
            y = attend(q, k_all, v_all, mask, dropout)
        else:  # the kernel F.scaled_dot_product_attention runs here, called directly for its logsumexp
            bias = th.zeros(mask.shape, dtype=q.dtype, device=q.device).masked_fill_(~mask, float("-inf"))
            y, lse = th.ops.aten._scaled_dot_product_flash_attention_for_cpu(q, k_all, v_all, 0.0, False, attn_mask=bias)
        y2 = y.transpose(1, 2).reshape(B, T, C)
        a = F.dropout(F.linear(y2, attn.proj.weight), dropout, self.training)
        x1 = x + (a if scale == 1.0 else scale * a)
        h2 = F.rms_norm(x1, (C,), self.mlp_norm.weight, self.mlp_norm.eps)
        u = F.linear(h2, mlp.up.weight)
        if mlp.gate is not None:
            g = F.linear(h2, mlp.gate.weight)
            gelu_g = F.gelu(g, approximate="tanh")
            act = gelu_g * u
        else:
            # The tanh approximation is the reference code's ``gelu_new``, and twice as fast as erf on CPU.
            act = F.gelu(u, approximate="tanh")
        m = F.dropout(F.linear(act, mlp.down.weight), dropout, self.training)
        out = x1 + (m if scale == 1.0 else scale * m)
        if saved is not None:
            saved.update(x=x, h1=h1, q=q, k_all=k_all, v_all=v_all, y=y, lse=lse, bias=bias, y2=y2)
            saved.update(x1=x1, h2=h2, u=u, act=act)
            if mlp.gate is not None:
                saved.update(g=g, gelu_g=gelu_g)
        return out


def _rms_norm_backward(grad: th.Tensor, x: th.Tensor, weight: th.Tensor, eps: float) -> tuple[th.Tensor, th.Tensor]:
    """Gradients of ``rms_norm(x) * weight`` with respect to ``x`` and ``weight``."""
    r = th.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps)
    xhat = x * r
    g_xhat = grad * weight
    g_x = r * (g_xhat - xhat * (g_xhat * xhat).mean(-1, keepdim=True))
    return g_x, (grad * xhat).flatten(0, -2).sum(0)


def _linear_backward(grad: th.Tensor, inp: th.Tensor, weight: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """Gradients of ``inp @ weight.T`` with respect to ``inp`` and ``weight``."""
    return grad @ weight, grad.flatten(0, -2).T @ inp.flatten(0, -2)


class _BlockFunction(th.autograd.Function):
    """:meth:`Block.compute` over a :class:`ConcatKV`, with its backward written out."""

    @staticmethod
    def forward(ctx, x, cos, sin, mask, prefix_k, prefix_v, block, scale, *weights):
        ctx.set_materialize_grads(False)
        kv = ConcatKV(prefix_k, prefix_v)
        saved: dict[str, th.Tensor] = {}
        out = block.compute(x, cos, sin, mask, kv, scale, saved=saved)
        ctx.block, ctx.scale, ctx.keys = block, scale, list(saved)
        ctx.save_for_backward(cos, sin, *saved.values())
        return out, kv.new_k, kv.new_v

    @staticmethod
    def backward(ctx, g_out, g_k_new, g_v_new):
        block, scale = ctx.block, ctx.scale
        cos, sin, *tensors = ctx.saved_tensors
        t = dict(zip(ctx.keys, tensors, strict=True))
        w_attn_norm, w_qkv, w_proj, w_mlp_norm, w_up, w_gate, w_down = block.weights()
        B, T, C = t["x"].shape
        if g_out is None:
            g_out = t["x"].new_zeros(B, T, C)

        # MLP branch
        g_act, g_w_down = _linear_backward(g_out if scale == 1.0 else scale * g_out, t["act"], w_down)
        g_w_gate = None
        if w_gate is not None:
            g_u = g_act * t["gelu_g"]
            g_g = th.ops.aten.gelu_backward(g_act * t["u"], t["g"], approximate="tanh")
            g_h2, g_w_up = _linear_backward(g_u, t["h2"], w_up)
            g_h2_gate, g_w_gate = _linear_backward(g_g, t["h2"], w_gate)
            g_h2 = g_h2 + g_h2_gate
        else:
            g_u = th.ops.aten.gelu_backward(g_act, t["u"], approximate="tanh")
            g_h2, g_w_up = _linear_backward(g_u, t["h2"], w_up)
        g_x1_norm, g_w_mlp_norm = _rms_norm_backward(g_h2, t["x1"], w_mlp_norm, block.mlp_norm.eps)
        g_x1 = g_out + g_x1_norm

        # Attention branch
        g_y2, g_w_proj = _linear_backward(g_x1 if scale == 1.0 else scale * g_x1, t["y2"], w_proj)
        H, hd = block.attn.n_heads, block.attn.head_dim
        g_y = g_y2.view(B, T, H, hd).transpose(1, 2)
        g_q, g_k_all, g_v_all = th.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward(
            g_y, t["q"], t["k_all"], t["v_all"], t["y"], t["lse"], 0.0, False, attn_mask=t["bias"]
        )
        M = g_k_all.shape[2] - T  # prefix length
        g_prefix_k = g_k_all[:, :, :M] if M > 0 else None
        g_prefix_v = g_v_all[:, :, :M] if M > 0 else None
        g_k, g_v = g_k_all[:, :, M:], g_v_all[:, :, M:]
        if g_k_new is not None:
            g_k = g_k + g_k_new
        if g_v_new is not None:
            g_v = g_v + g_v_new
        # RoPE: rotated = x * cos + swap(x) * sin, and swapping halves is its own transpose.
        g_rot = th.stack([g_q, g_k])
        g_qk = g_rot * cos + _swap_halves(g_rot * sin)
        g_qkv = th.cat([g_qk, g_v[None]]).permute(1, 3, 0, 2, 4).reshape(B, T, 3 * C)
        g_h1, g_w_qkv = _linear_backward(g_qkv, t["h1"], w_qkv)
        g_x_norm, g_w_attn_norm = _rms_norm_backward(g_h1, t["x"], w_attn_norm, block.attn_norm.eps)
        return (
            g_x1 + g_x_norm,
            None,
            None,
            None,
            g_prefix_k,
            g_prefix_v,
            None,
            None,
            g_w_attn_norm,
            g_w_qkv,
            g_w_proj,
            g_w_mlp_norm,
            g_w_up,
            g_w_gate,
            g_w_down,
        )
