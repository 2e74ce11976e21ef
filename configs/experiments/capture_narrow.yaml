# rules.yaml with the wide capture off: PSM2 slides onto the goal point with its jaw at the
# approach legs' 40 deg instead of the tool's full 80 deg (policies/scripted.py, CAPTURE_JAW).
# See rules.yaml and docs/results/planner_rules.md.
name: capture_narrow
policy: scripted
planner:
  capture_jaw: 0.6981317007977318   # 40 deg, the approach legs' opening, all the way (CAPTURE_JAW off)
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
