# estimate_running.yaml with the moving average of weight 0.1 (estimate_mean: moving); see there.
name: estimate_moving
policy: scripted
planner:
  estimate_mean: moving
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
