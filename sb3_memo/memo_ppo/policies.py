"""MemoPPO's policy names (the classes live in :mod:`sb3_memo.common.policies`)."""

from sb3_memo.common.policies import MemoActorCriticCnnPolicy, MemoActorCriticPolicy, MultiInputMemoActorCriticPolicy

MemoPolicy = MemoActorCriticPolicy
MlpMemoPolicy = MemoActorCriticPolicy
CnnMemoPolicy = MemoActorCriticCnnPolicy
MultiInputMemoPolicy = MultiInputMemoActorCriticPolicy
