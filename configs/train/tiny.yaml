# A tiny training run (10-35 s on 2 CPU cores): the whole pipeline of residual.yaml on
# the oracle with few episodes and steps, to check an installation or a change.
#   python scripts/train.py --config configs/train/tiny.yaml --out runs/tiny
default:
  tracker: oracle
  demo_episodes: 6
  bc_epochs: 1
  net_arch: [64, 64]
  total_timesteps: 600
  buffer_size: 10000
  batch_size: 64
  critic_warmup_steps: 100
  critic_pretrain_steps: 100
  eval_freq: 300
  eval_episodes: 4
  confirm_episodes: 4

NeedleRegrasp-v0: {}
