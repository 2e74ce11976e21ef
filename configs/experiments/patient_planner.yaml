# The scripted planner with more patience: it settles a full 60 steps before it plans (the
# default settles until the tracker's spread is under 0.4 of the goal tolerance, at most 30
# steps). Compare its cells with the same cells of the default scripted grid
# (docs/results/table1_scripted.md) to see how much of the PF-cPFrp gap is the planner's
# settling budget (docs/results/patient_planner.md):
#   python scripts/evaluate.py --grid patient_planner --out runs/patient_planner --jobs 2
name: patient_planner
policy: scripted
planner:
  max_settle_steps: 60
  settle_fraction: 0.0     # never stop settling early: the full 60 steps
trackers: [pf, cpfrp]
ee_noise:
  - [0, 0]
  - [1, 5]
keypoint_noise_px: [1, 3, 5]
trials: 30
seed: 0
n_particles: 2000
max_steps: 150
