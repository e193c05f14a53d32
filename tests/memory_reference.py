"""
Straightforward per-trial reference implementations of Memo, written the way the paper states it.

They share the block stack with the model (there is one), but none of its segmenting, batching,
ragged-row or cache logic: each trial is processed alone, in plain Python loops.
"""

from __future__ import annotations

import torch as th

from sb3_memo.memory import ConcatKV, MemoTransformer


def _run_plain(model: MemoTransformer, tokens: th.Tensor, positions: th.Tensor, mask: th.Tensor) -> th.Tensor:
    kvs = [ConcatKV(None, None) for _ in range(model.config.n_layers)]
    return model._run(tokens[None], positions[None], mask[None, None], kvs)[0]


def reference_rerun(model: MemoTransformer, row: th.Tensor, seg_len: int | list[int]) -> th.Tensor:
    """
    Memo/RMT as in the paper and the official code: every segment re-runs ``[P_i ; X_i ; Q]`` from
    scratch with a plain causal mask and positions ``arange``; ``P_{i+1} = [P_i ; S_i]`` (memo)
    or ``S_i`` (rmt). No KV is carried. ``seg_len`` may list the lengths of the first segments (the last
    one repeats).
    """
    cfg = model.config
    prefix = row.new_zeros(0, row.shape[-1])
    outs = []
    lengths = [seg_len] if isinstance(seg_len, int) else list(seg_len)
    a, i = 0, 0
    while a < len(row):
        length = lengths[min(i, len(lengths) - 1)]
        seg = row[a : a + length]
        a, i = a + length, i + 1
        full = len(seg) == length
        tokens = th.cat([prefix, seg] + ([model.summary_queries] if full else []))
        causal = th.ones(len(tokens), len(tokens), dtype=th.bool).tril()
        out = _run_plain(model, tokens, th.arange(len(tokens)), causal)
        outs.append(out[len(prefix) : len(prefix) + len(seg)])
        if full:
            summary = out[-cfg.l_sum :]
            prefix = th.cat([prefix, summary]) if cfg.variant == "memo" else summary
    return th.cat(outs)


def within_episode_steps(episode_starts: th.Tensor) -> list[int]:
    """The step of each token inside its inner episode, counted in a plain loop (0 at the trial start)."""
    steps: list[int] = []
    for i, start in enumerate(episode_starts.tolist()):
        steps.append(0 if i == 0 or start else steps[-1] + 1)
    return steps


def reference_full_context(model: MemoTransformer, row: th.Tensor, episode_starts: th.Tensor | None = None) -> th.Tensor:
    """
    FCT over a whole trial with an explicit mask: causal, optional window, optional no-IEA. With
    ``fct_positions="paper"``: the learned within-episode position is added to each token, RoPE rotates by the
    episode index, and every layer's sink key (value zero) is an extra key no query is masked from.
    """
    cfg = model.config
    T = len(row)
    t = th.arange(T)
    starts = th.zeros(T, dtype=th.bool) if episode_starts is None else episode_starts.bool()
    episode = starts.long().cumsum(0)
    mask = t[None, :] <= t[:, None]
    if cfg.stream_window is not None:
        mask &= t[None, :] > t[:, None] - cfg.stream_window
    if not cfg.inter_episode_attention:
        mask &= episode[None, :] == episode[:, None]
    if cfg.fct_positions != "paper":
        return _run_plain(model, row, t, mask)
    tokens = row + model.episode_position.weight[th.tensor(within_episode_steps(starts))]
    sinks = [model.attention_sink[i][None, :, None] for i in range(cfg.n_layers)]  # (1, H, 1, hd)
    kvs = [ConcatKV(sink, th.zeros_like(sink)) for sink in sinks]
    mask = th.cat([th.ones(T, 1, dtype=th.bool), mask], dim=1)
    return model._run(tokens[None], episode[None], mask[None, None], kvs)[0]


def reference_sequential_kv(model: MemoTransformer, row: th.Tensor, seg_len: int) -> th.Tensor:
    """
    Memo with memory held as KV, one trial at a time: used for the direct-KV ablation and for the
    streaming budget, where a summary's KV is fixed when it is written and the oldest memory
    tokens are evicted (no re-indexing of positions). Direct-KV places the tokens at their places in the
    interleaved stream of observations and summary queries (the paper's appendix), so memory keys always
    sit before the tokens that read them.
    """
    cfg = model.config
    L, l_sum = cfg.n_layers, cfg.l_sum
    budget = cfg.memory_budget
    mem_k: list[list[th.Tensor]] = [[] for _ in range(L)]  # per layer, one (H, 1, hd) entry per memory token
    mem_v: list[list[th.Tensor]] = [[] for _ in range(L)]
    outs, n = [], 0

    def held(layer: int) -> tuple[th.Tensor | None, th.Tensor | None]:
        ks, vs = mem_k[layer], mem_v[layer]
        if budget is not None:
            ks, vs = ks[-budget:], vs[-budget:]
        if not ks:
            return None, None
        return th.cat(ks, dim=1)[None], th.cat(vs, dim=1)[None]

    for a in range(0, len(row), seg_len):
        seg = row[a : a + seg_len]
        full = len(seg) == seg_len
        if cfg.direct_kv:
            base = a + n * l_sum  # a observations and n * l_sum queries came before
        else:
            base = n * l_sum if cfg.variant == "memo" else l_sum * (n > 0)
        tokens = th.cat([seg] + ([model.summary_queries] if full else []))
        positions = th.cat([base + th.arange(len(seg))] + ([base + seg_len + th.arange(l_sum)] if full else []))
        m = min(len(mem_k[0]), budget) if budget is not None else len(mem_k[0])
        mask = th.cat([th.ones(len(tokens), m, dtype=th.bool), th.ones(len(tokens), len(tokens), dtype=th.bool).tril()], 1)
        kvs = [ConcatKV(*held(i)) for i in range(L)]
        out = model._run(tokens[None], positions[None], mask[None, None], kvs)[0]
        outs.append(out[: len(seg)])
        if not full:
            continue
        if cfg.direct_kv:
            new = [(kv.new_k[0, :, len(seg) :], kv.new_v[0, :, len(seg) :]) for kv in kvs]
        else:
            enc_pos = n * l_sum + th.arange(l_sum) if cfg.variant == "memo" else th.arange(l_sum)
            m_enc = m if cfg.variant == "memo" else 0
            enc_mask = th.cat([th.ones(l_sum, m_enc, dtype=th.bool), th.ones(l_sum, l_sum, dtype=th.bool).tril()], 1)
            enc_kvs = [ConcatKV(*(held(i) if cfg.variant == "memo" else (None, None))) for i in range(L)]
            model._run(out[-l_sum:][None], enc_pos[None], enc_mask[None, None], enc_kvs)
            new = [(kv.new_k[0], kv.new_v[0]) for kv in enc_kvs]
        for i in range(L):
            if cfg.variant == "rmt":
                mem_k[i], mem_v[i] = [], []
            mem_k[i].extend(new[i][0].split(1, dim=1))
            mem_v[i].extend(new[i][1].split(1, dim=1))
        n += 1
    return th.cat(outs)


def reference(model: MemoTransformer, row: th.Tensor, episode_starts: th.Tensor | None = None, seg_len: int | None = None):
    """The reference matching the model's variant."""
    cfg = model.config
    seg_len = seg_len or cfg.l_seg
    if cfg.variant == "fct":
        return reference_full_context(model, row, episode_starts)
    if cfg.direct_kv or cfg.stream_window is not None:
        return reference_sequential_kv(model, row, seg_len)
    return reference_rerun(model, row, seg_len)
