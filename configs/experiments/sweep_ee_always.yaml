# sweep_ee.yaml with the planner's needle sweep in every episode; see sweep_ee.yaml.
name: sweep_ee_always
policy: scripted
planner:
  sweep: always
trackers: [pf, cpfrp]
ee_noise:
  - [1, 5]
  - [2, 10]
keypoint_noise_px: [1, 2, 3, 4, 5]
trials: 60
seed: 30
n_particles: 2000
max_steps: 150
