# Memoryless PPO with the PPO settings of memo_ppo.yml's trial entries and MLP heads of 64-64, for e.g.
# `sb3-memo compare --env sb3_memo/MultiGoalPointMazeTrial-v0 --algos memo_ppo ppo --conf-dir benchmarks/memoryless_baseline`
# (memo_ppo.yml here is a link to the bundled file).
sb3_memo/MultiGoalPointMazeTrial-v0:
  normalize: True
  n_envs: 4
  n_timesteps: !!float 2e6
  policy: 'MlpPolicy'
  n_steps: 2048
  batch_size: 2048
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.01
  learning_rate: !!float 3e-4
  clip_range: 0.2
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, net_arch=dict(pi=[64, 64], vf=[64, 64]))"

sb3_memo/DarkKeyToDoorTrial-v0:
  n_envs: 8
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  n_steps: 1024
  batch_size: 1024
  gae_lambda: 0.95
  gamma: 0.995
  n_epochs: 10
  ent_coef: 0.01
  learning_rate: !!float 3e-4
  clip_range: 0.2
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, net_arch=dict(pi=[64, 64], vf=[64, 64]))"

# A diagnostic, not a memory baseline: rl-zoo3's tuned PPO settings for CartPole-v1 (those of its ppo_lstm
# CartPoleNoVel entry) at memo_ppo.yml's CartPoleNoVel learning rate and normalisation, on the last two observations
# stacked, so the task needs no memory. `sb3-memo compare --env CartPoleNoVel-v1 --algos ppo --seeds 3 --conf-dir
# benchmarks/memoryless_baseline` (2026-12-18): finals 500, 496.2, 500; with `ortho_init=False` 137.6, 500, 220.6
# (docs/guide/learning_log.md, "Where PPO's ratio is far from 1, and a bisection of the swings").
CartPoleNoVel-v1:
  frame_stack: 2
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  n_envs: 8
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  n_steps: 32
  batch_size: 256
  gae_lambda: 0.8
  gamma: 0.98
  n_epochs: 20
  ent_coef: 0.0
  learning_rate: lin_5e-4
  clip_range: lin_0.2
  policy_kwargs: "dict(net_arch=dict(pi=[64], vf=[64]))"
