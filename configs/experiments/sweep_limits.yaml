# The needle sweep within PSM1's joint limits (policies/scripted.py, SWEEP_WITHIN_LIMITS, the
# default) against the sweep commanded in full (sweep_limits_off.yaml), on held-out seeds
# 2300..2399 (100 paired trials per cell), at the EE-noise levels where the planner sweeps. Chosen
# on these seeds; Table I's seeds 0..29 are the independent check. docs/results/sweep_limits.md:
#   python scripts/evaluate.py --grid sweep_limits --out runs/sweep_limits --jobs 2
#   python scripts/evaluate.py --grid sweep_limits_off --out runs/sweep_limits_off --jobs 2
#   python scripts/compare.py runs/sweep_limits runs/sweep_limits_off --names within,full --out runs/sweep_limits_compare
name: sweep_limits
policy: scripted
trackers: [pf, cpfrp]
ee_noise:
  - [0, 0]
  - [1, 5]
keypoint_noise_px: [1, 2, 3, 4, 5]
trials: 100
seed: 2300
n_particles: 2000
max_steps: 150
