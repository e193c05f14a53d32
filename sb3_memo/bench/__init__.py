"""Benchmarks behind ``sb3-memo bench``: inference memory, latency and FLOPs (:mod:`sb3_memo.bench.inference`)."""

from sb3_memo.bench.inference import InferenceSettings, run_inference_bench

__all__ = ["InferenceSettings", "run_inference_bench"]
