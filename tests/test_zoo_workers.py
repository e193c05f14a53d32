"""Two ``-optimize`` workers on one machine filling one Optuna study through a journal file."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import optuna


def test_two_workers_share_one_journal_storage(tmp_path: Path):
    storage = tmp_path / "study.log"  # the zoo opens a JournalStorage for a --storage ending in .log
    workers = [
        subprocess.Popen(
            [
                *(sys.executable, "-m", "sb3_memo.zoo", "train", "--algo", "memo_ppo", "--env", "CartPole-v1"),
                *("-optimize", "--n-trials", "2", "--storage", str(storage), "--study-name", "s"),
                *("-n", "256", "--n-evaluations", "1", "--eval-episodes", "1", "--sampler", "random", "--pruner", "none"),
                # One seed per worker, else both draw the same parameters; these two draw cheap trials
                *("--seed", str(seed), "--num-threads", "1", "--no-optim-plots", "-f", str(tmp_path / f"logs{seed}")),
            ],
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for seed in (1, 2)
    ]
    outputs = [worker.communicate(timeout=300)[0] for worker in workers]
    for worker, output in zip(workers, outputs, strict=True):
        assert worker.returncode == 0, output[-3000:]

    study = optuna.load_study(
        study_name="s", storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage)))
    )
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.COMPLETE] * 4
    assert sorted(t.number for t in study.trials) == [0, 1, 2, 3]
    # Each worker ran its own two trials: Optuna logs the number of every trial it finishes
    numbers = [{int(n) for n in re.findall(r"Trial (\d+) finished", output)} for output in outputs]
    assert [len(n) for n in numbers] == [2, 2] and numbers[0] | numbers[1] == {0, 1, 2, 3}
