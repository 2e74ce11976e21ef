NeedleRegrasp-v0:
  tracker: cpfrp
  seed: 0
  max_episode_steps: 150
  needle_radius_mm: 5.4
  env_kwargs: {}
  variants:
  - tracker: oracle
    env_kwargs:
      ee_pos_noise_m: 0.0
      ee_rot_noise_rad: 0.0
  - tracker: oracle
    env_kwargs:
      ee_pos_noise_m: 0.001
      ee_rot_noise_rad: 0.0872665
  - tracker: oracle
    env_kwargs:
      ee_pos_noise_m: 0.002
      ee_rot_noise_rad: 0.1745329
  - tracker: cpfrp
    env_kwargs:
      keypoint_noise_px: 1.0
  - tracker: cpfrp
    env_kwargs:
      keypoint_noise_px: 3.0
  - tracker: cpfrp
    env_kwargs:
      keypoint_noise_px: 5.0
  - tracker: cpfrp
    env_kwargs:
      keypoint_noise_px: 1.0
      ee_pos_noise_m: 0.001
      ee_rot_noise_rad: 0.0872665
  - tracker: cpfrp
    env_kwargs:
      keypoint_noise_px: 3.0
      ee_pos_noise_m: 0.001
      ee_rot_noise_rad: 0.0872665
  - tracker: cpfrp
    env_kwargs:
      keypoint_noise_px: 5.0
      ee_pos_noise_m: 0.001
      ee_rot_noise_rad: 0.0872665
  - tracker: cpfrp
    env_kwargs:
      keypoint_noise_px: 1.0
      ee_pos_noise_m: 0.002
      ee_rot_noise_rad: 0.1745329
  - tracker: cpfrp
    env_kwargs:
      keypoint_noise_px: 3.0
      ee_pos_noise_m: 0.002
      ee_rot_noise_rad: 0.1745329
  - tracker: cpfrp
    env_kwargs:
      keypoint_noise_px: 5.0
      ee_pos_noise_m: 0.002
      ee_rot_noise_rad: 0.1745329
  - tracker: pf
    env_kwargs:
      keypoint_noise_px: 1.0
  - tracker: pf
    env_kwargs:
      keypoint_noise_px: 3.0
  - tracker: pf
    env_kwargs:
      keypoint_noise_px: 5.0
  - tracker: pf
    env_kwargs:
      keypoint_noise_px: 1.0
      ee_pos_noise_m: 0.001
      ee_rot_noise_rad: 0.0872665
  - tracker: pf
    env_kwargs:
      keypoint_noise_px: 3.0
      ee_pos_noise_m: 0.001
      ee_rot_noise_rad: 0.0872665
  - tracker: pf
    env_kwargs:
      keypoint_noise_px: 5.0
      ee_pos_noise_m: 0.001
      ee_rot_noise_rad: 0.0872665
  - tracker: pf
    env_kwargs:
      keypoint_noise_px: 1.0
      ee_pos_noise_m: 0.002
      ee_rot_noise_rad: 0.1745329
  - tracker: pf
    env_kwargs:
      keypoint_noise_px: 3.0
      ee_pos_noise_m: 0.002
      ee_rot_noise_rad: 0.1745329
  - tracker: pf
    env_kwargs:
      keypoint_noise_px: 5.0
      ee_pos_noise_m: 0.002
      ee_rot_noise_rad: 0.1745329
  - tracker: oracle
    env_kwargs:
      ee_pos_noise_m: 0.001
      ee_rot_noise_rad: 0.0872665
      ee_filter: kinematic
  - tracker: oracle
    env_kwargs:
      ee_pos_noise_m: 0.002
      ee_rot_noise_rad: 0.1745329
      ee_filter: kinematic
  - tracker: cpfrp
    env_kwargs:
      keypoint_noise_px: 3.0
      ee_pos_noise_m: 0.001
      ee_rot_noise_rad: 0.0872665
      ee_filter: kinematic
  - tracker: cpfrp
    env_kwargs:
      keypoint_noise_px: 3.0
      ee_pos_noise_m: 0.002
      ee_rot_noise_rad: 0.1745329
      ee_filter: kinematic
  - tracker: pf
    env_kwargs:
      keypoint_noise_px: 3.0
      ee_pos_noise_m: 0.001
      ee_rot_noise_rad: 0.0872665
      ee_filter: kinematic
  - tracker: pf
    env_kwargs:
      keypoint_noise_px: 3.0
      ee_pos_noise_m: 0.002
      ee_rot_noise_rad: 0.1745329
      ee_filter: kinematic
  demo_episodes: 400
  demo_seed: 100000
  demo_noise: 0.5
  demo_noise_fraction: 0.5
  bc_epochs: 3
  bc_batch_size: 256
  bc_learning_rate: 0.001
  net_arch:
  - 256
  - 256
  total_timesteps: 30000
  learning_rate: 0.0001
  buffer_size: 300000
  batch_size: 256
  gamma: 0.98
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  policy_delay: 2
  action_noise_std: 0.3
  target_policy_noise: 0.05
  target_noise_clip: 0.1
  critic_warmup_steps: 3000
  critic_pretrain_steps: 3000
  rl_weight: 0.5
  bc_weight: 1.0
  q_filter: false
  clip_return: true
  eval_freq: 5000
  eval_episodes: 100
  eval_seed: 500000
  confirm_episodes: 500
  confirm_seed: 700000
  confirm_alpha: 0.05
