# filter_wait.yaml without the planner's wait for the kinematic EE filter (the planner plans as
# soon as the tracker's spread is small, as with raw detections); see filter_wait.yaml.
#   python scripts/evaluate.py --grid filter_nowait --out runs/filter_nowait --jobs 2
name: filter_nowait
policy: scripted
ee_filter: kinematic
planner:
  max_filter_settle_steps: 0
trackers: [pf, cpfrp]
ee_noise:
  - [1, 5]
  - [2, 10]
keypoint_noise_px: [1, 2, 3, 4, 5]
trials: 60
seed: 30
n_particles: 2000
max_steps: 150
