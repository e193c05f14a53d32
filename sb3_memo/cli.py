"""
The ``sb3-memo`` command.

Each command lives in its own module and registers its options with an ``add_arguments(parser)``
function that sets ``handler`` (a function of the parsed arguments returning the exit status).
Today: ``sb3-memo bench inference``, ``sb3-memo bench throughput``, ``sb3-memo bench train-memory``,
``sb3-memo compare`` and ``sb3-memo ablate``; a new command is one more ``add_parser`` block below.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence

from sb3_memo.bench import inference, throughput, train_memory
from sb3_memo.version import __version__


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``sb3-memo`` with every registered command."""
    parser = argparse.ArgumentParser(prog="sb3-memo", description="Memo transformer memory for Stable-Baselines3 PPO.")
    parser.add_argument("--version", action="version", version=__version__)
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    bench = commands.add_parser("bench", help="measure inference memory, latency and FLOPs, and training throughput")
    benches = bench.add_subparsers(dest="bench", metavar="BENCH", required=True)
    inference.add_arguments(
        benches.add_parser(
            "inference",
            help="KV memory, per-step latency and FLOPs of Memo, FCT, streaming variants and an LSTM",
            description="The paper's inference memory comparison, measured on this machine (see the docs' Benchmarks page).",
        )
    )

    throughput.add_arguments(
        benches.add_parser(
            "throughput",
            help="learn() env-steps/s of MemoPPO against RecurrentPPO, side by side",
            description="MemoPPO vs stock RecurrentPPO training throughput, with the time split (see the docs' MemoPPO page).",
        )
    )
    train_memory.add_arguments(
        benches.add_parser(
            "train-memory",
            help="peak memory of one training row (forward_trials + backward) at long trials, Memo vs FCT",
            description="Peak training memory of Memo and the full-context transformer, each row measured in a fresh "
            "process, beside the tokens attended per step (see the docs' Benchmarks API page).",
        )
    )
    from sb3_memo import ablate, compare

    compare.add_arguments(
        commands.add_parser(
            "compare",
            help="train algorithms from the zoo configs over seeds and compare them (MemoPPO against RecurrentPPO)",
            description="Train each algo on one env through rl-zoo3 and its zoo_configs/<algo>.yml entry, over seeds "
            "(up to --jobs processes at a time), evaluating periodically; print a table and write results.json, "
            "results.csv and PNG figures (see the docs' compare guide).",
        )
    )
    ablate.add_arguments(
        commands.add_parser(
            "ablate",
            help="the paper's claims as rows: Memo against FCT, RMT, AC-TBTT and its own ablations, over seeds",
            description="Train the variants that each claim compares (the env's memo_ppo.yml entry with memory "
            "overrides) through compare's machinery, evaluate the final models again where a claim is about inference, "
            "measure training memory, and write results.json, results.csv, claims.md and PNG figures.",
        )
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """
    Entry point of the ``sb3-memo`` console script.

    :param argv: Arguments (default: ``sys.argv[1:]``).
    :return: Exit status.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.command_line = shlex.join(["sb3-memo", *argv])
    return args.handler(args)


if __name__ == "__main__":
    raise SystemExit(main())
