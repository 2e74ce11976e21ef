# Hyperparameters of scripts/train.py (the learned policy: a residual on the closed-loop scripted
# planner, trained with TD3 from the planner's demonstrations), keyed by environment id as in
# rl-zoo3. "default" applies to every environment; an environment's section overrides it;
# `--set key=value` (dotted keys for env_kwargs, e.g. env_kwargs.keypoint_noise_px=3) and the
# explicit flags of scripts/train.py override both. Every key is documented in
# policies/training/config.py (TrainConfig); this file spells out its defaults.
default:
  tracker: oracle
  seed: 0
  max_episode_steps: 150
  needle_radius_mm: 5.4      # the environment's needle_radius (in m); 7 and 11.5 are real needles
  env_kwargs: {}
  variants: []               # per-episode conditions [{tracker, env_kwargs}, ...] (residual_noisy.yaml)
  # demonstrations of the scripted planner (seeds demo_seed, demo_seed + 1, ...)
  demo_episodes: 400
  demo_seed: 100000
  demo_noise: 0.5            # std of the residual's exploration noise (residual units) ...
  demo_noise_fraction: 0.5   # ... in this fraction of the demonstrations
  # behaviour cloning of the zero residual (the untrained policy is the planner)
  bc_epochs: 3
  bc_batch_size: 256
  bc_learning_rate: 1.0e-3
  # TD3 on the residual
  net_arch: [256, 256]
  total_timesteps: 30000
  learning_rate: 1.0e-4
  buffer_size: 300000
  batch_size: 256
  gamma: 0.98
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  policy_delay: 2
  action_noise_std: 0.3      # residual units (0.3 x RESIDUAL_SCALE of a full step)
  target_policy_noise: 0.05
  target_noise_clip: 0.1
  critic_warmup_steps: 3000  # gradient steps with the actor frozen (the critic learns its value)
  critic_pretrain_steps: 3000  # critic-only gradient steps on the pre-filled buffer before RL
  rl_weight: 0.5             # TD3+BC: actor loss = -rl_weight Q / mean|Q| + bc_weight BC
  bc_weight: 1.0             # pulls the residual toward 0 (toward the planner)
  q_filter: false            # true: BC term only where the zero residual has the higher Q
  clip_return: true          # clip TD targets to [-1/(1-gamma), 0], the returns -1/0 allows
  # periodic evaluation (deterministic, fixed seeds eval_seed, eval_seed + 1, ...)
  eval_freq: 5000
  eval_episodes: 100
  eval_seed: 500000
  # the fresh check: the best RL evaluation ships as model.zip only if it beats behaviour
  # cloning on these paired episodes (more gained than lost, McNemar p < confirm_alpha)
  confirm_episodes: 500
  confirm_seed: 700000
  confirm_alpha: 0.05

NeedleRegrasp-v0: {}
