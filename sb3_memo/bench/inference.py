"""
``sb3-memo bench inference``: the paper's "GPU memory usage comparison", measured on CPU.

For Memo, the full-context transformer (FCT), streaming Memo, streaming FCT and an LSTM-256
reference, at several trial steps ``t`` and env counts, it measures:

- **KV bytes per env**: :meth:`~sb3_memo.memory.MemoState.bytes_held` (keys and values of every
  layer that the state holds after ``t`` steps), and the preallocated bytes per env beside it. The
  LSTM holds its ``(h, c)``.
- **Per-step latency** of one batched :meth:`~sb3_memo.memory.MemoTransformer.step` for all envs,
  under ``torch.inference_mode()``. Memo variants are timed over a window of ``l_seg`` consecutive
  steps, which always contains exactly one segment close (summary queries, re-encoding and the
  ring write); their latency is the window's mean, so the close is amortised in it. FCT and the
  LSTM have no closes; they are timed over ``fct_steps`` steps and their latency is the median
  step. Each setting is timed ``repeats`` times (median over windows), each window from a fresh copy
  of the state at exactly ``t``. The median and the longest single step are reported beside it. All
  variants advance to each ``t`` together and their windows are interleaved, so that the variants
  compared at one ``t`` see the same load on a shared machine.
- **Model FLOPs per env-step**, counted with :class:`torch.utils.flop_counter.FlopCounterMode` at one
  env (they scale linearly with envs): ``((l_seg - 1) * normal + closing) / l_seg`` for Memo variants.
  FLOPs depend only on lengths, so the normal and the closing step are counted on one-env copies of
  the state whose within-segment count is set to 0 and to ``l_seg - 1`` (every normal step of a
  segment attends to the same slots, so this equals counting every step of the current segment;
  a test checks it).
  Attention is counted over every key slot that the kernel reads, masked slots included, as
  executed. FlopCounterMode has no CPU formula for ``scaled_dot_product_attention`` or ``lstm``, so
  both are registered here (two matmuls for attention; the gates' matmuls for the LSTM).
  Element-wise work (norms, RoPE, softmax, activations) is not counted.

How trial step ``t`` is reached: never by stepping ``t`` times. One env's trial of random inputs
(``th.randn``) is run through :meth:`~sb3_memo.memory.MemoTransformer.forward_trials` with
``return_state=True`` (the refresh path, which a test proves builds the same state as stepping),
continuing from the previous ``t`` with ``state=...``, so the whole chain of ``t`` costs one
prefill of the longest trial. This is the exact route for every variant, FCT included: no piece of
its O(t²) prefill took over 60 s here (16k to 32k: about 55 s), so no shortcut was needed. The
one-env state is then copied into a cache with room for the timed steps, so that no timed step has to
grow (and copy) the cache, and replicated to ``envs`` envs with :meth:`~sb3_memo.memory.MemoState.select`.

The model is untrained (random weights, random inputs): memory, latency and FLOPs depend only on
lengths, not on values.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch as th
from rich.console import Console
from rich.table import Table
from torch import nn
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from sb3_memo.memory import MemoConfig, MemoState, MemoTransformer

VARIANTS: tuple[str, ...] = ("memo", "fct", "stream_memo", "stream_fct", "lstm")
DEFAULT_ENVS: tuple[int, ...] = (1, 16)
DEFAULT_STEPS: tuple[int, ...] = (1024, 4096, 8192, 16384, 32768)
QUICK_ENVS: tuple[int, ...] = (1, 4)
QUICK_STEPS: tuple[int, ...] = (1024, 4096)
LSTM_HIDDEN = 256
# One torch thread: a second thread helps only while no other work holds the other core, and collapses when one
# does (the measurements are in the docs' measurement log).
DEFAULT_THREADS = 1
# The paper's Table "GPU memory usage comparison" (ExtObjNav, end of 32k steps, GPU).
PAPER_32K: dict[str, dict[str, float]] = {
    "memo": {"memory_mb": 51.8, "mflops": 17.61, "latency_ms": 5.3},
    "fct": {"memory_mb": 546.5, "mflops": 74.49, "latency_ms": 10.1},
}
# Targets at the longest trial step (memory and latency of FCT over Memo) and the streaming-Memo plateau.
TARGET_STEP, TARGET_SHORT_STEP = 32768, 4096
MEMORY_RATIO_TARGET, LATENCY_RATIO_TARGET, STREAM_RATIO_TARGET = 7.5, 4.0, 1.1
# Streaming budgets are the context at 24 segments (6k steps): 24 * l_sum + l_seg for Memo, 24 * l_seg for FCT
# (1024 and 6144 with the paper preset, as in the paper).
STREAM_SEGMENTS = 24


@dataclass
class InferenceSettings:
    """
    What ``sb3-memo bench inference`` runs.

    :param envs: Env counts (batch sizes of one ``step`` call).
    :param steps: Trial steps ``t`` at which to measure.
    :param variants: Any of ``memo``, ``fct``, ``stream_memo``, ``stream_fct``, ``lstm``.
    :param config: The base memory config (default: :meth:`MemoConfig.paper() <sb3_memo.memory.MemoConfig.paper>`);
        the variants change only ``variant`` and ``stream_window``.
    :param repeats: Timed windows per setting, each from a fresh copy of the state (median over windows reported).
    :param fct_steps: Timed steps per window for FCT and the LSTM (Memo variants time ``l_seg`` steps).
    :param warmup: Untimed steps before each window.
    :param threads: Torch intra-op threads (``None``: leave torch's setting, one per core).
    :param json_path: Where to write the results (``None``: don't write).
    :param seed: Seed of the weights and the random inputs.
    :param command: The command line, recorded in the results.
    """

    envs: Sequence[int] = DEFAULT_ENVS
    steps: Sequence[int] = DEFAULT_STEPS
    variants: Sequence[str] = VARIANTS
    config: MemoConfig = field(default_factory=lambda: MemoConfig.paper(seg_jitter=0.0))
    repeats: int = 1
    fct_steps: int = 32
    warmup: int = 2
    threads: int | None = DEFAULT_THREADS
    json_path: str | Path | None = "bench_results/inference.json"
    seed: int = 0
    command: str = ""


# ---------------------------------------------------------------------------------------------- models
def variant_config(name: str, base: MemoConfig) -> MemoConfig:
    """
    The memory config of a bench variant (not ``lstm``).

    :param name: ``memo``, ``fct``, ``stream_memo`` or ``stream_fct``.
    :param base: The config whose sizes are kept.
    :return: The config.
    """
    windows = {
        "stream_memo": STREAM_SEGMENTS * base.l_sum + base.l_seg,
        "stream_fct": STREAM_SEGMENTS * base.l_seg,
    }
    variant = "fct" if name.endswith("fct") else "memo"
    return base.replace(variant=variant, stream_window=windows.get(name), seg_jitter=0.0)


class LSTMReference(nn.Module):
    """
    The recurrent reference: one ``nn.LSTM`` layer stepped one token at a time; its state is ``(h, c)``.

    :param input_size: Token size (the memory core's ``d_model``).
    :param hidden_size: LSTM width (256, as RecurrentPPO's default ``lstm_hidden_size``).
    """

    def __init__(self, input_size: int, hidden_size: int = LSTM_HIDDEN) -> None:
        super().__init__()
        self.lstm = nn.LSTM(input_size, hidden_size, num_layers=1)

    def initial_state(self, batch_size: int, generator: th.Generator) -> tuple[th.Tensor, th.Tensor]:
        shape = (1, batch_size, self.lstm.hidden_size)  # (layers, B, hidden)
        return th.randn(shape, generator=generator), th.randn(shape, generator=generator)

    def step(self, x: th.Tensor, state: tuple[th.Tensor, th.Tensor]) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
        y, state = self.lstm(x[None], state)  # x[None]: (T=1, B, input)
        return y[0], state


# ---------------------------------------------------------------------------------------------- FLOPs
def _sdpa_flops(query, key, value, *args, out_shape=None, **kwargs) -> int:
    return sdpa_flop_count(query, key, value)


def _lstm_flops(input, hx, params, *args, out_shape=None, **kwargs) -> int:
    tokens = input[0] * input[1]  # (T, B, input)
    return sum(2 * tokens * w[0] * w[1] for w in params if len(w) == 2)  # the gates' weight matrices


# FlopCounterMode knows only the GPU attention kernels, so the CPU one is registered (the composite
# ``scaled_dot_product_attention`` decomposes into it). It has no LSTM formula, and ``lstm`` would decompose
# into CPU kernels it does not count either: registering the overload too stops the decomposition.
_FLOP_FORMULAS = {
    th.ops.aten._scaled_dot_product_flash_attention_for_cpu: _sdpa_flops,
    th.ops.aten.lstm: _lstm_flops,
    th.ops.aten.lstm.input: _lstm_flops,
}


def count_flops(fn) -> int:
    """
    FLOPs of one call of ``fn()`` (matmuls and attention).

    :param fn: A no-argument callable.
    :return: The FLOP count.
    """
    counter = FlopCounterMode(display=False, custom_mapping=_FLOP_FORMULAS)
    with counter:
        fn()
    return counter.get_total_flops()


def step_flops(model: MemoTransformer, state: MemoState) -> tuple[int, int | None]:
    """
    FLOPs of one env's normal step and segment-closing step (``None`` without summaries).

    FLOPs depend only on lengths, so they are counted on one-env copies of ``state`` whose
    within-segment count is set to 0 (a normal step: every normal step of a segment attends to the same
    slots) and to ``l_seg - 1`` (the step that closes the segment).

    :param model: The memory core; its parameters must not require grad when this runs under
        inference mode (FlopCounterMode's module tracker fails on the grad-less views made there).
    :param state: The state at the measured trial step (not modified).
    :return: ``(normal, closing)``.
    """
    cfg, x = model.config, th.zeros(1, model.config.d_model)
    counted = []
    for seg_len in (0, cfg.l_seg - 1) if cfg.uses_summaries else (None,):
        one = state.select([0])
        if seg_len is not None:
            one.seg_len.fill_(seg_len)
        counted.append(count_flops(lambda one=one: model.step(x, one)))
    return counted[0], counted[1] if cfg.uses_summaries else None


# ---------------------------------------------------------------------------------------------- states
def prefill_chain(model: MemoTransformer, steps: Sequence[int], gen: th.Generator) -> Iterator[tuple[int, MemoState, float]]:
    """
    One env's trial of random inputs, run through ``forward_trials`` up to each ``t`` in turn.

    Each piece continues the previous state, so reaching every ``t`` costs one prefill of the longest.

    :param model: The memory core (eval mode, under inference mode).
    :param steps: Trial steps to stop at.
    :param gen: Random generator of the inputs.
    :return: Yields ``(t, state after t steps, seconds this piece took)``.
    """
    state, done = None, 0
    for t in sorted(set(steps)):
        x = th.randn(1, t - done, model.config.d_model, generator=gen)  # (B=1, T, d)
        start = time.perf_counter()
        _, state = model.forward_trials(x, state=state, return_state=True)
        yield t, state, time.perf_counter() - start
        done = t


def reserve(model: MemoTransformer, state: MemoState, max_steps: int) -> MemoState:
    """
    A copy of ``state`` whose unbounded memory ring already has room for a trial of ``max_steps``.

    ``forward_trials`` sizes the ring to the trial so far, so the next write would double (and
    copy) the whole cache inside a timed step, and count the doubling as allocated memory.

    :param model: The memory core.
    :param state: The state (bounded rings are returned as they are).
    :param max_steps: Longest trial step the copy must hold without growing.
    :return: The state with room.
    """
    roomy = model.initial_state(state.batch_size, max_steps=max_steps)
    if model.config.memory_budget is not None or roomy.mem_capacity <= state.mem_capacity:
        return state
    slots = state.k.shape[3]
    # An unbounded ring never wraps (slot = seg_capacity + global index), so every slot keeps its place.
    roomy.k[:, :, :, :slots], roomy.v[:, :, :, :slots] = state.k, state.v
    for name in MemoState.COUNTERS:
        getattr(roomy, name).copy_(getattr(state, name))
    return roomy


# ---------------------------------------------------------------------------------------------- timing
def time_steps(step: Callable[[th.Tensor], Any], inputs: th.Tensor, warmup: int) -> list[float]:
    """
    Wall time of each ``step(x)`` for ``x`` in ``inputs[warmup:]``, after ``warmup`` untimed steps.

    :param step: Callable stepping the model with one ``(B, d)`` input.
    :param inputs: ``(warmup + n, B, d)`` inputs.
    :param warmup: Untimed leading steps.
    :return: Seconds per timed step.
    """
    times = []
    for i, x in enumerate(inputs):
        start = time.perf_counter()
        step(x)
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return times


def summarise_times(windows: list[list[float]], amortised: bool) -> dict[str, float]:
    """
    Step times of the timed windows, in ms.

    :param windows: Seconds per step, one list per window.
    :param amortised: Report the median over windows of each window's mean (Memo variants: the
        window is one segment, its close included) rather than the median single step.
    :return: ``step_ms`` (the headline latency), ``step_ms_mean``, ``step_ms_p50``, ``step_ms_max`` and
        each window's mean ``window_mean_ms``.
    """
    every = [t for w in windows for t in w]
    mean = statistics.median(statistics.fmean(w) for w in windows)
    p50 = statistics.median(every)
    return {
        "window_mean_ms": [1e3 * statistics.fmean(w) for w in windows],
        "step_ms": 1e3 * (mean if amortised else p50),
        "step_ms_mean": 1e3 * mean,
        "step_ms_p50": 1e3 * p50,
        "step_ms_max": 1e3 * max(every),
    }


# ---------------------------------------------------------------------------------------------- subjects
class MemorySubject:
    """
    A Memo/FCT variant at trial step ``t``: its one-env state with room for the timed steps, and its FLOPs.

    :param name: Bench variant name.
    :param model: Its memory core.
    :param t: The trial step.
    :param state: The one-env state after ``t`` steps.
    :param prefill_s: Seconds the prefill piece up to ``t`` took.
    :param settings: The bench settings.
    """

    def __init__(
        self, name: str, model: MemoTransformer, t: int, state: MemoState, prefill_s: float, settings: InferenceSettings
    ) -> None:
        cfg = model.config
        self.name, self.model, self.t, self.prefill_s, self.warmup = name, model, t, prefill_s, settings.warmup
        self.n_timed = cfg.l_seg if cfg.uses_summaries else settings.fct_steps
        self.base = reserve(model, state, t + settings.warmup + self.n_timed)
        self.flops = step_flops(model, self.base)

    def time_window(self, envs: int, gen: th.Generator) -> list[float]:
        """Seconds per step of one window, from a fresh copy of the state at exactly ``t`` for ``envs`` envs."""
        state = self.base.select([0] * envs)
        inputs = th.randn(self.warmup + self.n_timed, envs, self.model.config.d_model, generator=gen)  # (steps, B, d)
        return time_steps(lambda x: self.model.step(x, state), inputs, self.warmup)

    def row(self, envs: int, windows: list[list[float]]) -> dict[str, Any]:
        cfg, (normal, closing) = self.model.config, self.flops
        amortised = normal if closing is None else ((cfg.l_seg - 1) * normal + closing) / cfg.l_seg
        return {
            "variant": self.name,
            "envs": envs,
            "trial_step": self.t,
            "tokens_held_per_env": int(self.base.tokens_held()[0]),
            "bytes_held_per_env": int(self.base.bytes_held()[0]),
            "bytes_allocated_per_env": self.base.bytes_allocated() // self.base.batch_size,
            "timed_steps": self.n_timed,
            **summarise_times(windows, amortised=cfg.uses_summaries),
            "mflops_per_env_step": amortised / 1e6,
            "mflops_normal_step": normal / 1e6,
            "mflops_closing_step": None if closing is None else closing / 1e6,
            "prefill_s": self.prefill_s,
        }


class LSTMSubject:
    """
    The LSTM reference at trial step ``t``. Its state and cost do not depend on ``t``; it is timed at every ``t``
    from random ``(h, c)`` anyway, so that each row is a real measurement taken beside the others.

    :param lstm: The LSTM.
    :param t: The trial step.
    :param settings: The bench settings.
    """

    def __init__(self, lstm: LSTMReference, t: int, settings: InferenceSettings) -> None:
        self.lstm, self.t, self.warmup, self.n_timed = lstm, t, settings.warmup, settings.fct_steps
        gen = th.Generator().manual_seed(settings.seed)
        self.flops = count_flops(lambda: lstm.step(th.zeros(1, lstm.lstm.input_size), lstm.initial_state(1, gen)))
        self.state_bytes = 0

    def time_window(self, envs: int, gen: th.Generator) -> list[float]:
        """Seconds per step of one window for ``envs`` envs."""
        state = [self.lstm.initial_state(envs, gen)]

        def step(x: th.Tensor) -> None:
            state[0] = self.lstm.step(x, state[0])[1]

        inputs = th.randn(self.warmup + self.n_timed, envs, self.lstm.lstm.input_size, generator=gen)
        times = time_steps(step, inputs, self.warmup)
        h, c = state[0]
        self.state_bytes = (h.numel() + c.numel()) * h.element_size() // envs
        return times

    def row(self, envs: int, windows: list[list[float]]) -> dict[str, Any]:
        return {
            "variant": "lstm",
            "envs": envs,
            "trial_step": self.t,
            "tokens_held_per_env": None,
            "bytes_held_per_env": self.state_bytes,
            "bytes_allocated_per_env": self.state_bytes,
            "timed_steps": self.n_timed,
            **summarise_times(windows, amortised=False),
            "mflops_per_env_step": self.flops / 1e6,
            "mflops_normal_step": self.flops / 1e6,
            "mflops_closing_step": None,
            "prefill_s": 0.0,
        }


def measure(settings: InferenceSettings, console: Console) -> list[dict[str, Any]]:
    """
    Every row of the bench. All variants advance to each ``t`` together and their timed windows are
    interleaved, so that the variants compared at one ``t`` see the same load on a shared machine.

    :param settings: The bench settings.
    :param console: Where progress goes.
    :return: Rows ordered by variant, trial step and envs.
    """
    names = [v for v in VARIANTS if v in settings.variants]
    gens = {name: th.Generator().manual_seed(settings.seed + i) for i, name in enumerate(names)}
    th.manual_seed(settings.seed)
    # Inference only: no parameter requires grad (FlopCounterMode's module tracker also needs that under inference mode).
    models = {
        name: MemoTransformer(variant_config(name, settings.config)).eval().requires_grad_(False)
        for name in names
        if name != "lstm"
    }
    chains = {name: prefill_chain(model, settings.steps, gens[name]) for name, model in models.items()}
    lstm = LSTMReference(settings.config.d_model).eval().requires_grad_(False) if "lstm" in names else None
    rows = []
    for t in sorted(set(settings.steps)):
        subjects: dict[str, MemorySubject | LSTMSubject] = {}
        for name in names:
            if name == "lstm":
                subjects[name] = LSTMSubject(lstm, t, settings)
            else:
                t_reached, state, prefill_s = next(chains[name])
                subjects[name] = MemorySubject(name, models[name], t_reached, state, prefill_s, settings)
                del state
        for envs in settings.envs:
            windows: dict[str, list[list[float]]] = {name: [] for name in names}
            for _ in range(settings.repeats):
                for name in names:
                    windows[name].append(subjects[name].time_window(envs, gens[name]))
            for name in names:
                rows.append(subjects[name].row(envs, windows[name]))
                console.log(_progress_line(rows[-1]))
        del subjects
    return sorted(rows, key=lambda r: (names.index(r["variant"]), r["trial_step"], r["envs"]))


def _progress_line(row: dict[str, Any]) -> str:
    return (
        f"{row['variant']:>11} t={row['trial_step']:>6} envs={row['envs']:>3}: "
        f"{row['bytes_held_per_env'] / 1e6:8.2f} MB/env, {row['step_ms']:8.2f} ms/step, "
        f"{row['mflops_per_env_step']:7.2f} MFLOPs/env-step"
    )


# ---------------------------------------------------------------------------------------------- targets
def _find(rows: list[dict[str, Any]], variant: str, envs: int, t: int) -> dict[str, Any] | None:
    return next((r for r in rows if (r["variant"], r["envs"], r["trial_step"]) == (variant, envs, t)), None)


def judge_targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """
    The targets at ``t = 32768``: memory FCT/Memo >= 7.5 (per env, so judged once), latency
    FCT/Memo >= 4 per env count, and streaming Memo's latency at 32768 over 4096 <= 1.1 per env count.
    Targets whose rows were not measured are left out.

    :param rows: Bench rows.
    :return: One dict per judged target with ``name``, ``value``, ``target`` and ``passed``.
    """
    judged = []
    envs_all = sorted({r["envs"] for r in rows})
    for i, envs in enumerate(envs_all):
        memo, fct = _find(rows, "memo", envs, TARGET_STEP), _find(rows, "fct", envs, TARGET_STEP)
        if memo and fct:
            if i == 0:
                ratio = fct["bytes_held_per_env"] / memo["bytes_held_per_env"]
                judged.append(_target("memory FCT/Memo at 32768 (per env)", ratio, ">=", MEMORY_RATIO_TARGET))
            ratio = fct["step_ms"] / memo["step_ms"]
            judged.append(_target(f"latency FCT/Memo at 32768, {envs} envs", ratio, ">=", LATENCY_RATIO_TARGET))
        long, short = _find(rows, "stream_memo", envs, TARGET_STEP), _find(rows, "stream_memo", envs, TARGET_SHORT_STEP)
        if long and short:
            ratio = long["step_ms"] / short["step_ms"]
            judged.append(_target(f"streaming Memo latency 32768/4096, {envs} envs", ratio, "<=", STREAM_RATIO_TARGET))
    return judged


def _target(name: str, value: float, op: str, bound: float) -> dict[str, Any]:
    passed = value >= bound if op == ">=" else value <= bound
    return {"name": name, "value": value, "target": f"{op} {bound}", "passed": passed}


# ---------------------------------------------------------------------------------------------- output
_NAMES = {"memo": "Memo", "fct": "FCT", "stream_memo": "Memo-stream", "stream_fct": "FCT-stream", "lstm": "LSTM-256"}


def results_table(rows: list[dict[str, Any]], config: MemoConfig) -> Table:
    """The measured rows as a rich table."""
    memo_windows = f"{variant_config('stream_memo', config).stream_window}"
    fct_windows = f"{variant_config('stream_fct', config).stream_window}"
    table = Table(
        title="Inference on CPU: KV per env, per-step latency (whole batch), FLOPs per env-step",
        caption=f"Streaming windows: Memo {memo_windows}, FCT {fct_windows} tokens. Latency is amortised over the "
        "timed window (Memo: one l_seg segment, one close included).",
    )
    for col in ("variant", "envs", "trial step", "KV held/env MB", "alloc/env MB", "ms/step", "p50 ms", "max ms", "MFLOPs"):
        table.add_column(col, justify="left" if col == "variant" else "right")
    for r in rows:
        table.add_row(
            _NAMES[r["variant"]],
            str(r["envs"]),
            str(r["trial_step"]),
            f"{r['bytes_held_per_env'] / 1e6:.3f}",
            f"{r['bytes_allocated_per_env'] / 1e6:.3f}",
            f"{r['step_ms']:.2f}",
            f"{r['step_ms_p50']:.2f}",
            f"{r['step_ms_max']:.2f}",
            f"{r['mflops_per_env_step']:.2f}",
        )
    return table


def paper_table(rows: list[dict[str, Any]]) -> Table | None:
    """Ours beside the paper's Table at 32768 steps (``None`` if Memo and FCT at 32768 were not measured)."""
    envs_all = sorted({r["envs"] for r in rows if r["trial_step"] == TARGET_STEP})
    ours = {v: {e: _find(rows, v, e, TARGET_STEP) for e in envs_all} for v in ("memo", "fct")}
    if not envs_all or not all(ours[v][envs_all[0]] for v in ours):
        return None
    table = Table(title="At 32768 steps: the paper (GPU, ExtObjNav) beside ours (CPU, random inputs)")
    for col in ("", "paper Memo", "paper FCT", "ours Memo", "ours FCT"):
        table.add_column(col, justify="left" if not col else "right")
    first = envs_all[0]
    table.add_row(
        "Memory MB (ours: KV per env)",
        f"{PAPER_32K['memo']['memory_mb']}",
        f"{PAPER_32K['fct']['memory_mb']}",
        *(f"{ours[v][first]['bytes_held_per_env'] / 1e6:.1f}" for v in ("memo", "fct")),
    )
    table.add_row(
        "MFLOPs (ours: per env-step)",
        f"{PAPER_32K['memo']['mflops']}",
        f"{PAPER_32K['fct']['mflops']}",
        *(f"{ours[v][first]['mflops_per_env_step']:.2f}" for v in ("memo", "fct")),
    )
    for envs in envs_all:
        if ours["memo"][envs] and ours["fct"][envs]:
            table.add_row(
                f"Latency ms (ours: {envs} envs)",
                f"{PAPER_32K['memo']['latency_ms']}",
                f"{PAPER_32K['fct']['latency_ms']}",
                *(f"{ours[v][envs]['step_ms']:.2f}" for v in ("memo", "fct")),
            )
    return table


def ratio_table(rows: list[dict[str, Any]]) -> Table | None:
    """FCT over Memo (memory and latency) at every measured ``(t, envs)`` (``None`` without both)."""
    pairs = [(r, _find(rows, "fct", r["envs"], r["trial_step"])) for r in rows if r["variant"] == "memo"]
    pairs = [(m, f) for m, f in pairs if f is not None]
    if not pairs:
        return None
    table = Table(title="FCT / Memo")
    for col in ("trial step", "envs", "memory", "latency", "FLOPs"):
        table.add_column(col, justify="right")
    for m, f in pairs:
        table.add_row(
            str(m["trial_step"]),
            str(m["envs"]),
            f"{f['bytes_held_per_env'] / m['bytes_held_per_env']:.2f}x",
            f"{f['step_ms'] / m['step_ms']:.2f}x",
            f"{f['mflops_per_env_step'] / m['mflops_per_env_step']:.2f}x",
        )
    return table


def print_report(results: dict[str, Any], console: Console) -> None:
    """Print the tables and the PASS/MISS lines of a bench result."""
    rows = results["rows"]
    console.print(results_table(rows, MemoConfig(**results["meta"]["config"])))
    for table in (paper_table(rows), ratio_table(rows)):
        if table is not None:
            console.print(table)
    if not results["targets"]:
        console.print("Targets are defined at 32768 (and 4096) steps; not judged in this run.")
    for target in results["targets"]:
        verdict = "[green]PASS[/green]" if target["passed"] else "[red]MISS[/red]"
        console.print(f"{verdict} {target['name']}: {target['value']:.2f}x (target {target['target']})")
    meta = results["meta"]
    console.print(f"{meta['threads']} torch threads, {meta['machine']}, {meta['duration_s']:.0f} s")


# ---------------------------------------------------------------------------------------------- entry points
def machine_facts() -> dict[str, Any]:
    """
    This machine, as the benchmarks, ``sb3-memo compare`` and ``sb3-memo ablate`` record it.

    :return: ``platform``, ``processor`` (the CPU model: ``/proc/cpuinfo``'s where there is one, which names it
        where ``platform.processor()`` is often empty), ``cpu_count``, ``python`` and ``description``, all of it in
        words (``2-core x86_64 CPU (<model>), Linux``).
    """
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    return {
        "platform": platform.platform(),
        "processor": model,
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "description": f"{os.cpu_count()}-core {platform.machine()} CPU ({model}), {platform.system()}",
    }


def _load() -> float | None:
    """The 1-minute load average (other work on a shared machine slows the timings)."""
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def run_inference_bench(settings: InferenceSettings, console: Console | None = None) -> dict[str, Any]:
    """
    Run the bench and write its JSON.

    :param settings: What to run.
    :param console: Where progress and tables go (default: a new rich console).
    :return: ``{"meta": ..., "rows": [...], "targets": [...], "paper_32k": ...}``.
    """
    console = console if console is not None else Console()
    unknown = set(settings.variants) - set(VARIANTS)
    if unknown:
        raise ValueError(f"Unknown bench variants {sorted(unknown)}: use any of {VARIANTS}.")
    if min(settings.steps) < 1 or min(settings.envs) < 1 or settings.repeats < 1:
        raise ValueError("Trial steps, env counts and repeats must be positive.")
    threads_before = th.get_num_threads()
    th.set_num_threads(settings.threads or threads_before)
    start = time.perf_counter()
    load_before = _load()
    try:
        with th.inference_mode():
            rows = measure(settings, console)
        threads = th.get_num_threads()
    finally:
        th.set_num_threads(threads_before)  # the caller's setting (e.g. the rest of a test session)
    meta = {
        "command": settings.command,
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_facts()["description"],
        "torch": th.__version__,
        "threads": threads,
        "config": dataclasses.asdict(settings.config),
        "envs": list(settings.envs),
        "steps": sorted(set(settings.steps)),
        "repeats": settings.repeats,
        "fct_steps": settings.fct_steps,
        "warmup": settings.warmup,
        "inputs": "random (th.randn); untrained weights",
        "load_average_before_after": [load_before, _load()],
        "duration_s": time.perf_counter() - start,
    }
    results = {"meta": meta, "rows": rows, "targets": judge_targets(rows), "paper_32k": PAPER_32K}
    if settings.json_path is not None:
        path = Path(settings.json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(results, indent=2) + "\n")
    return results


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """
    The options of ``sb3-memo bench inference``.

    :param parser: The subcommand's parser.
    """
    parser.add_argument("--envs", type=int, nargs="+", default=None, help=f"env counts (default {DEFAULT_ENVS})")
    parser.add_argument("--steps", type=int, nargs="+", default=None, help=f"trial steps (default {DEFAULT_STEPS})")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS), help="what to measure")
    parser.add_argument("--threads", type=int, default=DEFAULT_THREADS, help=f"torch threads (default {DEFAULT_THREADS})")
    parser.add_argument("--repeats", type=int, default=None, help="timed windows per setting (default 1)")
    parser.add_argument("--fct-steps", type=int, default=None, help="timed steps for FCT/LSTM (default 32; --quick 8)")
    parser.add_argument("--json", default="bench_results/inference.json", help="results file ('' for none)")
    parser.add_argument("--quick", action="store_true", help=f"small run: envs {QUICK_ENVS}, steps {QUICK_STEPS}")
    parser.set_defaults(handler=main)


def settings_from_args(args: argparse.Namespace) -> InferenceSettings:
    """Bench settings from parsed ``sb3-memo bench inference`` options (``--quick`` sets defaults only)."""
    quick = args.quick
    return InferenceSettings(
        envs=args.envs or (QUICK_ENVS if quick else DEFAULT_ENVS),
        steps=args.steps or (QUICK_STEPS if quick else DEFAULT_STEPS),
        variants=args.variants,
        repeats=args.repeats or 1,
        fct_steps=args.fct_steps or (8 if quick else 32),
        threads=args.threads,
        json_path=args.json or None,
        command=getattr(args, "command_line", ""),
    )


def main(args: argparse.Namespace) -> int:
    """
    Run ``sb3-memo bench inference`` and print its report.

    :param args: Parsed options.
    :return: Exit status (0).
    """
    # A pipe or CI log gets a fixed width wide enough for the tables (rich would use 80 columns).
    console = Console(log_path=False) if sys.stdout.isatty() else Console(log_path=False, width=132)
    results = run_inference_bench(settings_from_args(args), console)
    print_report(results, console)
    if args.json:
        console.print(f"Results written to {args.json}")
    return 0
