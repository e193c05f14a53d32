# The full-context transformer baseline (the paper's FCT): MemoPPO with memory variant 'fct', run as the zoo algo
# memo_fct. Every step attends to the whole trial so far (no summaries; l_sum is unused).
#
# Same entries as memo_ppo.yml (same budgets, PPO settings and memory sizes) except `variant`; see memo_ppo.yml
# for what each entry was tuned on and its budget. tests/test_zoo.py checks that the files agree.

# Fallback for any other env (used by `python -m sb3_memo.zoo train`, never by `sb3-memo compare`).
default:
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'

# As memo_ppo.yml's CartPoleNoVel-v1 entry, with variant 'fct'. Not tuned yet.
CartPoleNoVel-v1:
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
  train_prefix: window
  window_grad: False
  prefix_grad_segments: 1
  reuse_prefix: True
  old_policy: behaviour
  policy_kwargs: "dict(ortho_init=False, shared_memory=False, net_arch=dict(pi=[64], vf=[64]),
                       memory_kwargs=dict(variant='fct', d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=64, l_sum=2, seg_jitter=0.2))"

# As memo_ppo.yml's PendulumNoVel-v1 entry, with variant 'fct'. Not tuned yet.
PendulumNoVel-v1:
  normalize: True
  n_envs: 4
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  n_steps: 1024
  batch_size: 128
  gae_lambda: 0.95
  gamma: 0.9
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: lin_1e-3
  clip_range: 0.2
  use_sde: True
  sde_sample_freq: 4
  train_prefix: state
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, net_arch=dict(pi=[64], vf=[64]),
                       memory_kwargs=dict(variant='fct', d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=32, l_sum=4))"

# As memo_ppo.yml's sb3_memo/TMaze50-v0 entry, with variant 'fct'. Not tuned yet.
sb3_memo/TMaze50-v0: &tmaze
  n_envs: 8
  n_timesteps: !!float 5e5
  policy: 'MlpPolicy'
  n_steps: 128
  batch_size: 128
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.01
  learning_rate: !!float 3e-4
  clip_range: 0.2
  train_prefix: grad
  old_policy: behaviour
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, net_arch=dict(pi=[64], vf=[64]),
                       memory_kwargs=dict(variant='fct', d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=16, l_sum=2, seg_jitter=0.2))"

# The T-Maze of corridor 50 in 204-step trials (4 episodes, a new clue each): TMaze50's entry, budget 1e5 steps.
sb3_memo/TMaze50Trial-v0:
  <<: *tmaze
  n_timesteps: !!float 1e5

# As memo_ppo.yml's sb3_memo/TMaze200-v0 entry, with variant 'fct'. Not tuned yet.
sb3_memo/TMaze200-v0:
  <<: *tmaze
  learning_rate: !!float 1e-3
  train_prefix: window
  old_policy: update
  n_timesteps: !!float 5e5
  n_steps: 512
  batch_size: 512
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, shared_memory=False, net_arch=dict(pi=[64], vf=[64]),
                       memory_kwargs=dict(variant='fct', d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=32, l_sum=4))"

# As memo_ppo.yml's sb3_memo/TMaze1000-v0 entry, with variant 'fct'. Not tuned yet.
sb3_memo/TMaze1000-v0:
  <<: *tmaze
  learning_rate: !!float 1e-3
  train_prefix: window
  old_policy: update
  n_envs: 4
  n_timesteps: !!float 2e6
  n_steps: 2048
  batch_size: 2048
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, net_arch=dict(pi=[64], vf=[64]),
                       memory_kwargs=dict(variant='fct', d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=64, l_sum=4))"

# As memo_ppo.yml's sb3_memo/DarkKeyToDoorTrial-v0 entry, with variant 'fct'. Not tuned on its own. `sb3-memo compare
# --env sb3_memo/DarkKeyToDoorTrial-v0 --algos memo_fct --seeds 3` (1M, 2026-12-18, 737-941 s per run with one other
# run on the 2 cores): final trial return 7.35, 6.65, 13.65; in-context gains over 100 trials per model
# (benchmarks/icl_gain.py) 0.48, 0.17, 0.29, against memo_ppo's 0.47, 0.16, 0.12 in the same seeds.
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
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, net_arch=dict(pi=[64], vf=[64]),
                       memory_kwargs=dict(variant='fct', d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=64, l_sum=8))"

# As memo_ppo.yml's sb3_memo/MultiGoalPointMazeTrial-v0 entry, with variant 'fct'. Not tuned yet.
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
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, net_arch=dict(pi=[64], vf=[64]),
                       memory_kwargs=dict(variant='fct', d_model=64, n_layers=2, n_heads=4, d_ff=128, l_seg=128, l_sum=16))"
