# estimate_running.yaml with the kinematic EE filter, cPFrp only (the two EE-noise rows); with the
# filter the planner's default is the moving average (estimate_moving_filter.yaml). See
# estimate_running.yaml and docs/results/estimate_mean.md:
#   python scripts/evaluate.py --grid estimate_running_filter --out runs/estimate_running_filter --jobs 2
#   python scripts/evaluate.py --grid estimate_moving_filter --out runs/estimate_moving_filter --jobs 2
#   python scripts/compare.py runs/estimate_running_filter runs/estimate_moving_filter --names running,moving --out runs/estimate_filter_compare
name: estimate_running_filter
policy: scripted
ee_filter: kinematic
planner:
  estimate_mean: running
trackers: [cpfrp]
ee_noise:
  - [1, 5]
  - [2, 10]
keypoint_noise_px: [1, 3, 5]
trials: 60
seed: 30
n_particles: 2000
max_steps: 150
