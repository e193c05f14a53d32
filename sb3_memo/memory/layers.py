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
        """Normalise ``x`` over its last axis and apply the gain."""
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


def apply_rope(x: th.Tensor, cos: th.Tensor, sin: th.Tensor) -> th.Tensor:
    """
    Rotate ``(B, H, T, hd)`` queries or keys by their positions (rotate-half convention).

    With the tables of :func:`rope_angles`, ``[x1, x2] -> [x1 cos - x2 sin, x2 cos + x1 sin]``.
    """
    # Rolling by half a head is ``[x2, x1]`` in one op (a chunk and a cat under autograd are two nodes).
    return (x * cos + x.roll(x.shape[-1] // 2, dims=-1) * sin).to(x.dtype)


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
    Multi-head attention with RoPE over a :class:`KVSource`.

    :param config: The memory config.
    """

    def __init__(self, config: MemoConfig) -> None:
        super().__init__()
        self.n_heads, self.head_dim = config.n_heads, config.head_dim
        self.qkv = nn.Linear(config.d_model, 3 * config.d_model, bias=False)
        self.proj = nn.Linear(config.d_model, config.d_model, bias=False)
        self.dropout = config.dropout

    def forward(self, x: th.Tensor, cos: th.Tensor, sin: th.Tensor, mask: th.Tensor, kv: KVSource) -> th.Tensor:
        """
        Attend from the ``(B, T, d_model)`` tokens ``x`` to everything ``kv`` holds after storing their keys and values.

        :param x: ``(B, T, d_model)`` input tokens (already normed).
        :param cos: RoPE table of :func:`rope_angles` for the tokens' positions.
        :param sin: RoPE table of :func:`rope_angles` for the tokens' positions.
        :param mask: ``(B, 1, T, K)`` boolean attention mask over the ``K`` keys (see :func:`attend`).
        :param kv: Where the keys and values are read from and written to.
        :return: ``(B, T, d_model)``.
        """
        B, T, C = x.shape
        qkv = self.qkv(x).view(B, T, 3, self.n_heads, self.head_dim).permute(2, 0, 3, 1, 4)  # (3, B, H, T, hd)
        q, k = apply_rope(qkv[:2], cos, sin)  # queries and keys rotated in one go
        v = qkv[2]
        k_all, v_all = kv.extend(k, v)  # (B, H, K, hd)
        y = attend(q, k_all, v_all, mask, self.dropout if self.training else 0.0)
        return self.proj(y.transpose(1, 2).reshape(B, T, C))


class MLP(nn.Module):
    """
    GELU MLP (tanh approximation), or the LLaMA gated variant ``down(gelu(gate(x)) * up(x))``.

    :param config: The memory config.
    """

    def __init__(self, config: MemoConfig) -> None:
        super().__init__()
        self.gated = config.mlp == "gated"
        self.up = nn.Linear(config.d_model, config.d_ff, bias=False)
        self.gate = nn.Linear(config.d_model, config.d_ff, bias=False) if self.gated else None
        self.down = nn.Linear(config.d_ff, config.d_model, bias=False)

    def forward(self, x: th.Tensor) -> th.Tensor:
        """Apply the MLP to ``(..., d_model)`` tokens."""
        # The tanh approximation is the reference code's ``gelu_new``, and twice as fast as erf on CPU.
        if self.gate is not None:
            return self.down(F.gelu(self.gate(x), approximate="tanh") * self.up(x))
        return self.down(F.gelu(self.up(x), approximate="tanh"))


class GRUGate(nn.Module):
    """
    GTrXL's GRU-type gate in place of a residual sum (Parisotto et al., 2020, "Stabilizing Transformers for
    Reinforcement Learning"): ``r = sigmoid(W_r y + U_r x)``, ``z = sigmoid(W_z y + U_z x - b_g)``,
    ``h = tanh(W_g y + U_g (r * x))``, output ``(1 - z) * x + z * h``.

    ``b_g`` is learned and starts at ``gate_bias``: with ``z`` near 0 the block starts close to the identity,
    which is what the gate is for.

    :param d_model: Width of the residual stream.
    :param gate_bias: Initial ``b_g``.
    """

    def __init__(self, d_model: int, gate_bias: float = 2.0) -> None:
        super().__init__()
        self.w = nn.Linear(d_model, 3 * d_model, bias=False)  # W_r, W_z, W_g on the branch output
        self.u = nn.Linear(d_model, 2 * d_model, bias=False)  # U_r, U_z on the stream
        self.u_g = nn.Linear(d_model, d_model, bias=False)
        self.bias = nn.Parameter(th.full((d_model,), float(gate_bias)))

    def forward(self, x: th.Tensor, y: th.Tensor) -> th.Tensor:
        """Gate the branch output ``y`` into the stream ``x`` (both ``(..., d_model)``)."""
        wr, wz, wg = self.w(y).chunk(3, dim=-1)
        ur, uz = self.u(x).chunk(2, dim=-1)
        r = th.sigmoid(wr + ur)
        z = th.sigmoid(wz + uz - self.bias)
        h = th.tanh(wg + self.u_g(r * x))
        return x + z * (h - x)


class Block(nn.Module):
    """
    Pre-norm transformer block: ``x + attn(norm(x))``, then ``x + mlp(norm(x))``.

    With ``residual="gru"`` both sums are GTrXL gates instead, ``gate(x, relu(attn(norm(x))))`` and
    ``gate(x, relu(mlp(norm(x))))`` (:class:`GRUGate`).

    :param config: The memory config.
    """

    def __init__(self, config: MemoConfig) -> None:
        super().__init__()
        self.attn_norm = RMSNorm(config.d_model, config.norm_eps)
        self.attn = CausalSelfAttention(config)
        self.mlp_norm = RMSNorm(config.d_model, config.norm_eps)
        self.mlp = MLP(config)
        # Without dropout an identity: a zero-rate dropout is still an op per residual branch and call.
        self.resid_dropout = nn.Dropout(config.dropout) if config.dropout > 0 else nn.Identity()
        gated = config.residual == "gru"
        self.attn_gate = GRUGate(config.d_model) if gated else None
        self.mlp_gate = GRUGate(config.d_model) if gated else None

    def forward(
        self, x: th.Tensor, cos: th.Tensor, sin: th.Tensor, mask: th.Tensor, kv: KVSource, scale: float = 1.0
    ) -> th.Tensor:
        """
        Run the block on ``(B, T, d_model)`` tokens; the arguments are those of :meth:`CausalSelfAttention.forward`.

        :param scale: Factor on both residual branches (for a block kept under depth dropout).
        :return: ``(B, T, d_model)``.
        """
        # ``scale`` rescales the residual branches of a block kept under depth dropout.
        h = self.resid_dropout(self.attn(self.attn_norm(x), cos, sin, mask, kv))
        h = h if scale == 1.0 else scale * h
        x = x + h if self.attn_gate is None else self.attn_gate(x, F.relu(h))
        h = self.resid_dropout(self.mlp(self.mlp_norm(x)))
        h = h if scale == 1.0 else scale * h
        return x + h if self.mlp_gate is None else self.mlp_gate(x, F.relu(h))
