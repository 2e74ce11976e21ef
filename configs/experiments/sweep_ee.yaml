# The two EE-noise rows of Table I on held-out seeds 30..89 (60 paired trials per cell), raw EE
# detections, scripted planner, without the needle sweep; sweep_ee_always.yaml is the same grid
# with it, the measurement behind SWEEP_MAX_EE_FRACTION (policies/scripted.py: the planner sweeps
# at 1 mm / 5 deg, not at 2 mm / 10 deg). docs/results/sweep.md:
#   python scripts/evaluate.py --grid sweep_ee_always --out runs/sweep_ee_always --jobs 2
#   python scripts/evaluate.py --grid sweep_ee --out runs/sweep_ee --jobs 2
#   python scripts/compare.py runs/sweep_ee_always runs/sweep_ee --names sweep,no-sweep --out runs/sweep_ee_compare
name: sweep_ee
policy: scripted
planner:
  sweep: never
trackers: [pf, cpfrp]
ee_noise:
  - [1, 5]
  - [2, 10]
keypoint_noise_px: [1, 2, 3, 4, 5]
trials: 60
seed: 30
n_particles: 2000
max_steps: 150
