# The scripted planner's needle sweep (policies/scripted.py, SWEEP_ANGLE) on held-out seeds 30..89
# (60 paired trials per cell), without EE noise, where the planner sweeps by default. sweep_never
# is the same grid without it; the sweep's angle and axis were chosen on these seeds (Table I's
# seeds 0..29 are the independent check). docs/results/sweep.md:
#   python scripts/evaluate.py --grid sweep --out runs/sweep --jobs 2
#   python scripts/evaluate.py --grid sweep_never --out runs/sweep_never --jobs 2
#   python scripts/compare.py runs/sweep runs/sweep_never --names sweep,no-sweep --out runs/sweep_compare
name: sweep
policy: scripted
trackers: [pf, cpfrp]
ee_noise:
  - [0, 0]
keypoint_noise_px: [1, 2, 3, 4, 5]
trials: 60
seed: 30
n_particles: 2000
max_steps: 150
