# sweep.yaml without the planner's needle sweep; see sweep.yaml.
name: sweep_never
policy: scripted
planner:
  sweep: never
trackers: [pf, cpfrp]
ee_noise:
  - [0, 0]
keypoint_noise_px: [1, 2, 3, 4, 5]
trials: 60
seed: 30
n_particles: 2000
max_steps: 150
