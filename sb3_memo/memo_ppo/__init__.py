"""MemoPPO: PPO with a Memo transformer memory (a subclass of sb3-contrib's RecurrentPPO)."""

from sb3_memo.memo_ppo.memo_ppo import MemoPPO
from sb3_memo.memo_ppo.policies import CnnMemoPolicy, MemoPolicy, MlpMemoPolicy, MultiInputMemoPolicy

__all__ = ["CnnMemoPolicy", "MemoPPO", "MemoPolicy", "MlpMemoPolicy", "MultiInputMemoPolicy"]
