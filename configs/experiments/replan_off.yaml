# rules.yaml with the re-planning off (policies/scripted.py: FALLBACK_AZIMUTHS, AVOID_FAILED_CONE).
# See rules.yaml and docs/results/planner_rules.md.
name: replan_off
policy: scripted
planner:
  fallback_azimuths: 0     # no finer azimuths after a long wait for a plan (FALLBACK_AZIMUTHS off)
  avoid_failed: false      # a retry may come from the failed approach direction (AVOID_FAILED_CONE off)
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
