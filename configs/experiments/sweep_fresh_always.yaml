# sweep_fresh.yaml with the planner's needle sweep in every episode; see sweep_fresh.yaml.
name: sweep_fresh_always
policy: scripted
planner:
  sweep: always
trackers: [pf, cpfrp]
ee_noise:
  - [1, 5]
keypoint_noise_px: [1, 3, 5]
trials: 60
seed: 90
n_particles: 2000
max_steps: 150
