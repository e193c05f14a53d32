"""Reusable parts shared by the algorithms: trial history buffers, trial wrappers and callbacks."""

from sb3_memo.common.callbacks import InContextCallback, evaluate_in_context
from sb3_memo.common.wrappers import TrialWrapper, make_trial_vec_env

__all__ = ["InContextCallback", "TrialWrapper", "evaluate_in_context", "make_trial_vec_env"]
