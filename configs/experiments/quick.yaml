# A small grid that exercises every part of the evaluation in well under a minute.
name: quick
policy: learned
trackers: [pf, cpfrp]
ee_noise:
  - [0, 0]
  - [2, 10]
keypoint_noise_px: [1, 5]
trials: 3
seed: 0
n_particles: 500
max_steps: 150
