# The planner acting on the running mean of the tracker's estimates (the episode's last 50,
# ESTIMATE_MEMORY in policies/scripted.py; the default with raw EE detections), on held-out seeds
# 30..89 (60 paired trials per cell, raw EE detections, scripted planner, 1 / 3 / 5 px);
# estimate_moving.yaml is the same grid with the moving average of weight 0.1 it used before.
# estimate_*_filter.yaml: the same two with the kinematic EE filter. docs/results/estimate_mean.md:
#   python scripts/evaluate.py --grid estimate_running --out runs/estimate_running --jobs 2
#   python scripts/evaluate.py --grid estimate_moving --out runs/estimate_moving --jobs 2
#   python scripts/compare.py runs/estimate_running runs/estimate_moving --names running,moving --out runs/estimate_compare
name: estimate_running
policy: scripted
planner:
  estimate_mean: running
trackers: [pf, cpfrp]
ee_noise:
  - [0, 0]
  - [1, 5]
  - [2, 10]
keypoint_noise_px: [1, 3, 5]
trials: 60
seed: 30
n_particles: 2000
max_steps: 150
