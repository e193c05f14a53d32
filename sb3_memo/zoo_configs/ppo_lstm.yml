# Stock sb3-contrib RecurrentPPO ("ppo_lstm" in rl-zoo3) on sb3-memo's benchmarks, matched to memo_ppo.yml.
#
# Matched budgets: for every env, ppo_lstm.yml, memo_ppo.yml, memo_fct.yml and memo_rmt.yml share n_timesteps,
# n_envs, n_steps, batch_size, n_epochs, gamma, gae_lambda, clip_range, ent_coef and observation normalisation
# (tests/test_zoo.py checks it). Besides the policy (a 64-unit LSTM with a separate critic LSTM here, about 35k
# trunk parameters; a 1-layer d_model=64 transformer there, about 33k), only tuned settings may differ: the
# learning rate and reward normalisation (memo_ppo.yml's CartPoleNoVel entry changes both).
#
# Fairness to RecurrentPPO: it back-propagates only inside one rollout (n_steps per env) and inside one minibatch
# (batch_size transitions, cut into sequences), starting from stored LSTM states. So on the memory tasks n_steps and
# batch_size are at least twice the episode (or trial) length: every rollout holds at least one whole episode and a
# minibatch can carry the clue to the decision. The rest is the zoo's recurrent recipe (ppo_lstm.yml's tuned
# CartPoleNoVel/PendulumNoVel entries): ortho_init=False, ReLU, LSTM 64, enable_critic_lstm, pi=[64], vf=[64].
#
# "Not tuned yet" means: nobody has run a search or a full-budget training of this entry on this machine. Step
# budgets marked "estimate" are guesses from the task's size. "Speed here" is env-steps/s of training measured with
# `sb3-memo compare` over 4k-8k env-steps (1 to 16 rollouts, the first included), 2 runs in parallel with 1 torch
# thread each, on this 2-core CPU while other jobs shared it (load ~2); durations are budget / speed, so estimates
# too. Replace them with measured ones.

# Fallback for any other env (used by `python -m sb3_memo.zoo train`, never by `sb3-memo compare`). The zoo's
# own ppo_lstm default says policy 'MlpPolicy', which RecurrentPPO does not have.
default:
  n_timesteps: !!float 1e6
  policy: 'MlpLstmPolicy'

# The zoo's tuned entry, unchanged (rl-zoo3 hyperparams/ppo_lstm.yml; zoo benchmark: 500 +- 0 at 100k steps).
# Here: not re-tuned. `sb3-memo compare` (3 seeds, 100k, 2026-12-14, twice): final 414 +- 121 (243, 500, 500) both
# times; 150 +- 13 s per run in the later run (718 env-steps/s, 2 runs sharing the 2 cores; 198 s in the earlier).
CartPoleNoVel-v1:
  normalize: True
  n_envs: 8
  n_timesteps: !!float 1e5
  policy: 'MlpLstmPolicy'
  n_steps: 32
  batch_size: 256
  gae_lambda: 0.8
  gamma: 0.98
  n_epochs: 20
  ent_coef: 0.0
  learning_rate: lin_0.001
  clip_range: lin_0.2
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, lstm_hidden_size=64, enable_critic_lstm=True,
                       net_arch=dict(pi=[64], vf=[64]))"

# The zoo's tuned entry, unchanged (zoo benchmark: -217.9 +- 140.1 at 100k steps). batch_size is RecurrentPPO's
# default 128, written out so that memo_ppo.yml can match it. Here: not re-tuned. `sb3-memo compare --env
# PendulumNoVel-v1 --algos memo_ppo ppo_lstm --seeds 3` (100k, 2026-12-16): finals -227, -153, -153 (IQM -178);
# 614-1424 s per run (111 env-steps/s, with 2-4 other runs on the 2 cores).
PendulumNoVel-v1:
  normalize: True
  n_envs: 4
  n_timesteps: !!float 1e5
  policy: 'MlpLstmPolicy'
  n_steps: 1024
  batch_size: 128
  gae_lambda: 0.95
  gamma: 0.9
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: !!float 1e-3
  clip_range: 0.2
  use_sde: True
  sde_sample_freq: 4
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, lstm_hidden_size=64, enable_critic_lstm=True,
                       net_arch=dict(pi=[64], vf=[64]))"

# Passive T-Maze, corridor 50 (51-step episodes). Not tuned yet; starting point: the zoo's recurrent recipe with
# n_steps = batch_size = 128 >= 2 x 51. Budget 5e5 steps: a scouting run (seed 0, Tanh) was still at chance (eval
# 0.52) after 80k steps (229 s); `sb3-memo compare --quick` (3 seeds, 50k): 0.48 +- 0.05, 173 s per run.
sb3_memo/TMaze50-v0: &tmaze
  n_envs: 8
  n_timesteps: !!float 5e5
  policy: 'MlpLstmPolicy'
  n_steps: 128
  batch_size: 128
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.01
  learning_rate: !!float 3e-4
  clip_range: 0.2
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, lstm_hidden_size=64, enable_critic_lstm=True,
                       net_arch=dict(pi=[64], vf=[64]))"

# The T-Maze of corridor 50 in 204-step trials (4 episodes, a new clue each): TMaze50's entry, budget 1e5 steps.
sb3_memo/TMaze50Trial-v0:
  <<: *tmaze
  n_timesteps: !!float 1e5

# Corridor 200 (201-step episodes). Not tuned yet; as TMaze50 with n_steps = batch_size = 512 >= 2 x 201.
# Budget 5e5 steps. `sb3-memo compare` (3 seeds, 2026-12-14): eval 0.45 +- 0 at the end (chance), 1610-1870 s per
# run (270-314 env-steps/s, 2 runs sharing the 2 cores).
sb3_memo/TMaze200-v0:
  <<: *tmaze
  n_timesteps: !!float 5e5
  n_steps: 512
  batch_size: 512

# Corridor 1000 (1001-step episodes). Not tuned yet; n_steps = batch_size = 2048 >= 2 x 1001, 4 envs.
# Budget 2e6 steps (estimate); speed here: 167 env-steps/s, so ~3.3 h (estimate).
sb3_memo/TMaze1000-v0:
  <<: *tmaze
  n_envs: 4
  n_timesteps: !!float 2e6
  n_steps: 2048
  batch_size: 2048

# Dark-Key-To-Door in 500-step trials (the paper's key-door task; the paper trains with AMAGO for ~40M steps).
# Not tuned yet; starting point: the zoo's recurrent recipe with n_steps = batch_size = 1024 >= 2 x 500.
# Budget 1e6 steps (the issue's target budget). gamma 0.995 since 2026-12-18, matched to memo_ppo.yml's entry, where it
# gave MemoPPO a larger in-context gain. Measured 2026-12-18 beside memo_ppo's entry, `sb3-memo compare --env
# sb3_memo/DarkKeyToDoorTrial-v0 --algos memo_ppo ppo_lstm --seeds 1` (one seed, 1M, other runs on the 2 cores): final
# trial return 5.8 (best 10.8 at 625k), in-context gain 0.06 over 100 trials, 6410 s (memo_ppo: 8.95, 0.47, 1153 s).
# At gamma 0.99 with ent_coef 0.03: 6.25 (4806 s).
# Measured: docs/guide/learning_log.md, "Dark-Key-To-Door".
sb3_memo/DarkKeyToDoorTrial-v0:
  n_envs: 8
  n_timesteps: !!float 1e6
  policy: 'MlpLstmPolicy'
  n_steps: 1024
  batch_size: 1024
  gae_lambda: 0.95
  gamma: 0.995
  n_epochs: 10
  ent_coef: 0.01
  learning_rate: !!float 3e-4
  clip_range: 0.2
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, lstm_hidden_size=64, enable_critic_lstm=True,
                       net_arch=dict(pi=[64], vf=[64]))"

# Multi-goal PointMaze in 2000-step trials (medium maze, 3 objects; the paper's ExtObjNav at CPU scale).
# Not tuned yet; n_steps = batch_size = 2048 >= the trial, 4 envs. Budget 2e6 steps, as memo_ppo.yml's entry (not
# run here).
sb3_memo/MultiGoalPointMazeTrial-v0:
  normalize: True
  n_envs: 4
  n_timesteps: !!float 2e6
  policy: 'MlpLstmPolicy'
  n_steps: 2048
  batch_size: 2048
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.01
  learning_rate: !!float 3e-4
  clip_range: 0.2
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, lstm_hidden_size=64, enable_critic_lstm=True,
                       net_arch=dict(pi=[64], vf=[64]))"
