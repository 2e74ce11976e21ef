# The default scripted planner on held-out seeds 30..89 (60 paired trials per cell, raw EE
# detections, 1 / 3 / 5 px, the three EE-noise rows of Table I): the reference that the planner's
# rules are compared against, episode by episode (capture_narrow.yaml: the wide capture off;
# replan_off.yaml: the re-planning off). docs/results/planner_rules.md:
#   python scripts/evaluate.py --grid rules --out runs/rules --jobs 2
#   python scripts/evaluate.py --grid capture_narrow --out runs/capture_narrow --jobs 2
#   python scripts/evaluate.py --grid replan_off --out runs/replan_off --jobs 2
#   python scripts/compare.py runs/rules runs/capture_narrow --names wide,narrow --out runs/capture_compare
#   python scripts/compare.py runs/rules runs/replan_off --names replan,no-replan --out runs/replan_compare
name: rules
policy: scripted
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
