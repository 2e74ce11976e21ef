# Hyperparameters of scripts/train.py (TD3 + HER warm-started from the scripted planner), keyed by
# environment id as in rl-zoo3. "default" applies to every environment; an environment's section
# overrides it; `--set key=value` (dotted keys for env_kwargs, e.g. env_kwargs.keypoint_noise_px=3)
# and the explicit flags of scripts/train.py override both. Every key is documented in
# policies/training/config.py (TrainConfig); this file spells out its defaults.
default:
  tracker: oracle
  seed: 0
  max_episode_steps: 150
  needle_radius_mm: 5.4      # the environment's needle_radius (in m); 7 and 11.5 are real needles
  env_kwargs: {}
  variants: []               # per-episode conditions [{tracker, env_kwargs}, ...] (td3_her_noisy.yaml)
  # demonstrations of the scripted planner (seeds demo_seed, demo_seed + 1, ...)
  demo_episodes: 2000
  demo_seed: 100000
  demo_noise: 0.3            # std of the noise added to PSM2's executed motion (DART) ...
  demo_noise_fraction: 0.5   # ... in this fraction of the demonstrations
  # behaviour-cloning warm start of the actor, then DAgger rounds labelled by the planner
  bc_epochs: 40
  bc_batch_size: 256
  bc_learning_rate: 1.0e-3
  dagger_rounds: 3
  dagger_episodes: 400
  dagger_epochs: 15
  dagger_seed: 200000
  # TD3 + HER fine-tuning
  net_arch: [256, 256]
  total_timesteps: 20000
  learning_rate: 1.0e-4
  buffer_size: 300000
  batch_size: 256
  gamma: 0.98
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  policy_delay: 2
  action_noise_std: 0.05
  target_policy_noise: 0.05
  target_noise_clip: 0.1
  n_sampled_goal: 4
  goal_selection_strategy: future
  critic_warmup_steps: 5000  # gradient steps with the actor frozen (the critic learns its value)
  critic_pretrain_steps: 5000  # critic-only gradient steps on the pre-filled buffer before RL
  rl_weight: 0.05            # TD3+BC: actor loss = -rl_weight Q / mean|Q| + bc_weight BC
  bc_weight: 1.0
  q_filter: false            # true: BC term only where the teacher's action has the higher Q
  clip_return: true          # clip TD targets to [-1/(1-gamma), 0], the returns -1/0 allows
  # periodic evaluation (deterministic, fixed seeds eval_seed, eval_seed + 1, ...)
  eval_freq: 5000
  eval_episodes: 100
  eval_seed: 500000

NeedleRegrasp-v0: {}
