"""MemoPPO: PPO with a Memo transformer memory (a subclass of sb3-contrib's RecurrentPPO)."""
