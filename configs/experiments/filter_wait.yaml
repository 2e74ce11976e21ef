# The scripted planner with the kinematic EE filter, on held-out seeds 30..89 (60 paired trials
# per cell, the two EE-noise rows of Table I): with the filter the planner first holds still
# until the filtered detections are accurate enough (policies/scripted.py, FILTER_FRACTION: 75
# steps at 2 mm / 10 deg, 20 at 1 mm / 5 deg). filter_nowait.yaml is the same grid without that
# wait; compare the two episode by episode (docs/results/filter_wait.md). The wait's constants
# were chosen on these seeds (Table I's seeds 0..29 are the independent check):
#   python scripts/evaluate.py --grid filter_wait --out runs/filter_wait --jobs 2
#   python scripts/evaluate.py --grid filter_nowait --out runs/filter_nowait --jobs 2
#   python scripts/compare.py runs/filter_wait runs/filter_nowait --names wait,no-wait --out runs/filter_compare
name: filter_wait
policy: scripted
ee_filter: kinematic
trackers: [pf, cpfrp]
ee_noise:
  - [1, 5]
  - [2, 10]
keypoint_noise_px: [1, 2, 3, 4, 5]
trials: 60
seed: 30
n_particles: 2000
max_steps: 150
