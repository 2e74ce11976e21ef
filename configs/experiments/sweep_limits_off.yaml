# sweep_limits.yaml with the needle sweep commanded in full (PSM1 clamped at its joint limits); see
# sweep_limits.yaml.
name: sweep_limits_off
policy: scripted
planner:
  sweep_within_limits: false
trackers: [pf, cpfrp]
ee_noise:
  - [0, 0]
  - [1, 5]
keypoint_noise_px: [1, 2, 3, 4, 5]
trials: 100
seed: 2300
n_particles: 2000
max_steps: 150
