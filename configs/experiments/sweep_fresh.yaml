# The needle sweep's rule at 1 mm / 5 deg checked on fresh seeds 90..149 (60 paired trials per
# cell, raw EE detections, scripted planner), without the sweep; sweep_fresh_always.yaml is the
# same grid with it. The rule (SWEEP_MAX_EE_FRACTION, policies/scripted.py) was chosen on seeds
# 30..89 (sweep_ee*.yaml); these seeds were not used for any choice. docs/results/sweep.md:
#   python scripts/evaluate.py --grid sweep_fresh_always --out runs/sweep_fresh_always --jobs 2
#   python scripts/evaluate.py --grid sweep_fresh --out runs/sweep_fresh --jobs 2
#   python scripts/compare.py runs/sweep_fresh_always runs/sweep_fresh --names sweep,no-sweep --out runs/sweep_fresh_compare
name: sweep_fresh
policy: scripted
planner:
  sweep: never
trackers: [pf, cpfrp]
ee_noise:
  - [1, 5]
keypoint_noise_px: [1, 3, 5]
trials: 60
seed: 90
n_particles: 2000
max_steps: 150
