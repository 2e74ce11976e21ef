# rules.yaml on fresh seeds 90..149, used for no choice (with replan_off_fresh.yaml, the
# re-planning's check there). docs/results/planner_rules.md:
#   python scripts/evaluate.py --grid rules_fresh --out runs/rules_fresh --jobs 2
#   python scripts/evaluate.py --grid replan_off_fresh --out runs/replan_off_fresh --jobs 2
#   python scripts/compare.py runs/rules_fresh runs/replan_off_fresh --names replan,no-replan --out runs/replan_fresh_compare
name: rules_fresh
policy: scripted
trackers: [pf, cpfrp]
ee_noise:
  - [0, 0]
  - [1, 5]
  - [2, 10]
keypoint_noise_px: [1, 3, 5]
trials: 60
seed: 90
n_particles: 2000
max_steps: 150
