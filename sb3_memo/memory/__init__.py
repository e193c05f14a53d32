"""The Memo memory core: config, transformer blocks, cached acting state and segmented training forward."""

from sb3_memo.memory.config import MemoConfig
from sb3_memo.memory.layers import Block, ConcatKV, RMSNorm, attend
from sb3_memo.memory.state import CacheKV, MemoState
from sb3_memo.memory.transformer import MemoTransformer

__all__ = ["Block", "CacheKV", "ConcatKV", "MemoConfig", "MemoState", "MemoTransformer", "RMSNorm", "attend"]
