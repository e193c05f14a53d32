"""sb3-memo: Memo, a memory-efficient transformer memory for PPO, as a Stable-Baselines3 plugin."""

from sb3_memo import envs  # noqa: F401  (registers the ``sb3_memo/...`` gymnasium ids)
from sb3_memo.memo_ppo import CnnMemoPolicy, MemoPolicy, MemoPPO, MlpMemoPolicy, MultiInputMemoPolicy
from sb3_memo.memory import MemoConfig, MemoState, MemoTransformer
from sb3_memo.version import __version__

__all__ = [
    "CnnMemoPolicy",
    "MemoConfig",
    "MemoPPO",
    "MemoPolicy",
    "MemoState",
    "MemoTransformer",
    "MlpMemoPolicy",
    "MultiInputMemoPolicy",
    "__version__",
]
