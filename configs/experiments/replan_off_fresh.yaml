# replan_off.yaml on fresh seeds 90..149; see rules_fresh.yaml.
name: replan_off_fresh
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
seed: 90
n_particles: 2000
max_steps: 150
