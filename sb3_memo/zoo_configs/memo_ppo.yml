# MemoPPO (Memo memory) on sb3-memo's benchmarks, matched to ppo_lstm.yml (stock RecurrentPPO).
#
# memo_fct.yml and memo_rmt.yml hold the same entries with `variant: fct` / `variant: rmt` (the paper's
# full-context transformer and RMT baselines, registered as the algos memo_fct and memo_rmt); tests/test_zoo.py
# checks that they differ from this file only there. Matched budgets: every entry shares n_timesteps, n_envs,
# n_steps, batch_size, n_epochs, gamma, gae_lambda, clip_range, ent_coef and observation normalisation with
# ppo_lstm.yml. The learning rate and reward normalisation are each algorithm's own (tuned settings, not budgets;
# the CartPoleNoVel entries differ). The trunk is a 1-layer d_model=64 transformer (about 33k parameters, against about 35k for the
# LSTM 64 with its critic LSTM); the CartPoleNoVel entry gives the critic its own core, so about 66k there.
#
# Memory keys (policy_kwargs.memory_kwargs, see sb3_memo.memory.MemoConfig): variant, d_model, n_layers, n_heads,
# d_ff, residual ("add" | "gru"), l_seg (a summary every l_seg steps), l_sum (summary tokens), seg_jitter, dropout,
# stream_window (streaming KV budget, in training and acting), tbptt_segments (the AC-TBTT baseline), direct_kv
# (ablation). MemoPPO's own keys go at the top level: train_prefix ("window", the default | "grad" | "no_grad" |
# "state"), prefix_grad_segments, window_grad, reuse_prefix, old_policy, max_history, partial_updates,
# lr_warmup_steps.
#
# "Not tuned yet" means: nobody has run a search or a full-budget training of this entry on this machine. Step
# budgets marked "estimate" are guesses from the task's size. "Speed here" is env-steps/s of training measured with
# `sb3-memo compare` over 4k-8k env-steps (1 to 16 rollouts, the first included), 2 runs in parallel with 1 torch
# thread each, on this 2-core CPU while other jobs shared it (load ~2); durations are budget / speed, so estimates
# too. Replace them with measured ones.

# Fallback for any other env (used by `python -m sb3_memo.zoo train`, never by `sb3-memo compare`).
default:
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'

# Tuned by hand on this machine (the runs are in docs/guide/learning_log.md, "CartPoleNoVel"). The zoo's tuned
# ppo_lstm entry with SB3's default Tanh, lr lin_5e-4, rewards not normalised, segment randomisation 0.2 with
# old_policy "behaviour", and a separate critic core (shared_memory=False, as the zoo's enable_critic_lstm=True).
# The recipe: train_prefix window with window_grad False re-runs, under no_grad, only from one segment before the
# rollout, and reuse_prefix runs that prefix once per update (1.36x faster learn()). Measured 2026-12-17 on a 2-core
# AMD EPYC, `sb3-memo compare --env CartPoleNoVel-v1 --algos memo_ppo --seeds 6` (100k, seeds 0-2 beside ppo_lstm):
# finals 377.6, 500, 192.6, 499.1, 500, 500 (IQM 469), 299-443 s per run with one other run on the cores; the same
# entry without reuse_prefix 431.1, 460.7, 361.1, 488.2, 195.2, 232.5 (IQM 371); ppo_lstm 500, 500, 500. Trained in
# turns with ppo_lstm's entry in one process (benchmarks/entry_wall_time.py, seeds 0-5): 0.91-1.09x its wall time,
# finals 500, 470.6, 497.5, 194.6, 204.8, 147.2 (ppo_lstm 296.8, 263.2, 500, 492.5, 500, 500). Seeds 6-11
# (2026-12-25, `--seeds 3 --first-seed 6`, then 9): 420.6, 500, 497.8, 194.8, 466.0, 482.9, 201-253 s per run, so 7
# of 12 at 475 (IQM 478); ppo_lstm's seeds 6-11 306.5, 500, 429.0, 419.3, 500, 222.1 (7 of 12, IQM 477). gamma 0.99
# with normalize True did better, 9 of 12 (IQM 495), but gamma is matched with ppo_lstm.yml (learning_log.md, "The
# longer horizon at twelve seeds").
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
                       memory_kwargs=dict(variant='memo', d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=64, l_sum=2, seg_jitter=0.2))"

# Starting point: the zoo's tuned ppo_lstm entry (PPO settings, gSDE). One shared memory trunk (shared_memory=False,
# the critic's own core, did worse here). l_seg 32 <= batch_size / 2, so the summary writer gets gradients with
# train_prefix "state". A linear learning-rate decay (lin_1e-3) since 2026-12-16, once MemoPPO's schedules stopped at
# progress 0 (the last update of a 1e5 budget had run at a negative learning rate): seeds 0-2 ended at -184, -152,
# -172 against -480, -223, -210 at a constant 1e-3. `sb3-memo compare --env PendulumNoVel-v1 --algos memo_ppo ppo_lstm
# --seeds 6` (100k, 2026-12-16): finals -184, -152, -172, -184, -237, -144 (IQM -173; ppo_lstm -227, -153, -153,
# -125, -131, -129, IQM -142); 102-253 s per run against ppo_lstm's 340-843 s, 2-4 processes on the 2 cores.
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
                       memory_kwargs=dict(variant='memo', d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=32, l_sum=4))"

# Passive T-Maze, corridor 50. PPO settings as ppo_lstm.yml's TMaze50 entry. It keeps the settings it was measured
# with (2026-12-14): train_prefix "grad", lr 3e-4, segment randomisation 0.2 with the acting log-probabilities as
# PPO's old policy. l_seg 16, l_sum 2: 3 summaries before the junction. The 5e5 budget is for RecurrentPPO;
# --quick trains 50k. `sb3-memo compare --quick` (3 seeds, 50k, 2026-12-16, 544 s): finals 1.0, 1.0, 1.0, 0.9
# reached at 25k, 37.5k, 25k; 73 s per run. With TMaze200's settings (lr 1e-3, the default recipe) `--quick` did worse here
# (2026-12-16): 1.0 at 37.5k in 2 seeds, finals 0.55, 0.55, 1.0: 128-step minibatches hold about 2.5 decisions.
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
                       memory_kwargs=dict(variant='memo', d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=16, l_sum=2, seg_jitter=0.2))"

# The T-Maze of corridor 50 in 204-step trials (4 episodes, a new clue each): TMaze50's entry, budget 1e5 steps.
# The streaming row of `sb3-memo ablate` trains here and evaluates at 2-8x the trial length.
sb3_memo/TMaze50Trial-v0:
  <<: *tmaze
  n_timesteps: !!float 1e5

# Corridor 200. As TMaze50 with n_steps = batch_size = 512, l_seg 32, l_sum 4 (6 summaries, 24 memory tokens
# before the junction), lr 1e-3, the default recipe, and the critic's own memory core (shared_memory=False, as
# RecurrentPPO's enable_critic_lstm=True). `sb3-memo compare --env sb3_memo/TMaze200-v0 --algos memo_ppo --seeds 3`
# (5e5 steps, 2026-12-16, 963-1559 s per run with 2 other runs on the 2 cores): eval 1.0 reached at 250k, 187k,
# 187k and held to the end; finals 1.0, 1.0, 1.0. With the shared trunk: 1.0 at 125k, 125k, 250k, finals 0.55,
# 1.0, 1.0 (seed 0 fell back at the end). With lr 3e-4, one seed of three learned (at 500k). Re-run to 6 seeds on
# the code of 2026-12-17 (`--seeds 6 --resume`): finals 1.0 in all six, 1.0 reached at 125k-312k, 852-1943 s per run;
# with prefix_grad_segments 0, 4 of 6.
sb3_memo/TMaze200-v0:
  <<: *tmaze
  learning_rate: !!float 1e-3
  train_prefix: window
  old_policy: update
  n_timesteps: !!float 5e5
  n_steps: 512
  batch_size: 512
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, shared_memory=False, net_arch=dict(pi=[64], vf=[64]),
                       memory_kwargs=dict(variant='memo', d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=32, l_sum=4))"

# Corridor 1000. n_steps = batch_size = 2048, 4 envs, l_seg 64, l_sum 4 (15 summaries, 60 memory tokens at the
# junction, against 1000 for the full-context transformer). Budget 2e6 steps. `sb3-memo compare --env
# sb3_memo/TMaze1000-v0 --algos memo_ppo --seeds 3` (2026-12-16, 2274-2519 s per run, 817-904 env-steps/s with
# 2-3 runs on the 2 cores): eval 1.0 from 1.75M (seed 0) and from 1M (seed 2) to the end; seed 1 at chance.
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
                       memory_kwargs=dict(variant='memo', d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=64, l_sum=4))"

# Dark-Key-To-Door in 500-step trials (the paper's key-door task; the paper trains with AMAGO for ~40M steps,
# l_seg 256 / l_sum 32 at 4 layers). CPU-sized: 1 layer, l_seg 64, l_sum 8 (8x compression, as the paper), the
# default recipe (train_prefix "window") with rows of up to 1024 steps. Budget 1e6 steps (the issue's target budget).
# 1 layer since 2026-12-17 (2 before: 5.15 at 1M, one seed). gamma 0.995 (a 200-step horizon, four episodes) since
# 2026-12-18: `sb3-memo compare --env sb3_memo/DarkKeyToDoorTrial-v0 --algos memo_ppo --seeds 6` (1M, 632-1078 s per
# run with one other run on the 2 cores): final trial return 8.95, 7.55, 8.3, 7.25, 7.5, 10.75 (IQM 8.08), and
# in-context gains over 100 new trials per model (benchmarks/icl_gain.py) of 0.47, 0.16, 0.12, 0.18, 0.24, 0.34 (IQM
# 0.23); at gamma 0.99 in the same code, 3 seeds: 7.45, 6.6, 6.75 and gains 0.17, 0.02, 0.05; a memoryless PPO's
# gains -0.06 to 0.11 at either gamma. At 3M (2 seeds, 2260-2528 s per run, 2026-12-24): 11.6 and 9.75, gains 0.44
# and 0.29. Every run: docs/guide/learning_log.md, "Dark-Key-To-Door".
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
                       memory_kwargs=dict(variant='memo', d_model=64, n_layers=1, n_heads=4, d_ff=128, l_seg=64, l_sum=8))"

# Multi-goal PointMaze in 2000-step trials (the paper's ExtObjNav at CPU scale). Not tuned yet; l_seg 128,
# l_sum 16 (8x compression), rows of up to 2048 steps, the default recipe. `sb3-memo compare --algos memo_ppo ppo
# --seeds 1 --conf-dir benchmarks/memoryless_baseline` (2M, 2026-12-16): final trial return 11.6 (best 16.0 at 1M),
# success 0.31, SPL 0.25 per episode; memoryless PPO 9.7, 0.31, 0.26. No in-context gain yet (success by episode
# 0.30, 0.25, 0.40, 0.35). 4104 s (513 env-steps/s, with 1-3 other runs on the 2 cores). Without the shaping
# (--env-kwargs geodesic_shaping:0.0) or the reward in the token (prev_reward:False), 2026-12-25: no gain either,
# success 0.24-0.30 against the memoryless PPO's 0.29-0.46. At gamma 0.995, with two layers or one (3 seeds, 1965-2718 s
# per run): no gain either, success 0.26-0.33. With one object (1M, 3 seeds, 1285-1689 s per run): no gain either; both
# agents learn to wait at the maze's centre. With one object and progress paid only towards a target already seen
# (--env-kwargs n_objects:1 sighted_shaping:True, 1M, 3 seeds, 1166-1388 s per run): the first in-context gain, SPL
# rising over a trial's episodes (balanced gain IQM +0.10, memoryless PPO -0.02; without the reward in the token
# +0.08 against +0.02), the memoryless PPO still succeeding more often. With three objects and that option (1M, 3
# seeds, 1333-2560 s per run beside other runs): a larger gain in 2 of 3 seeds (SPL IQM +0.09 against +0.02), from a
# weaker first episode; without the reward in the token no clear gain (+0.05 against +0.03) (docs/guide/learning_log.md,
# MultiGoalPointMaze trial).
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
                       memory_kwargs=dict(variant='memo', d_model=64, n_layers=2, n_heads=4, d_ff=128, l_seg=128, l_sum=16))"
