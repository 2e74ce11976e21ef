# estimate_running_filter.yaml with the moving average (the default with the filter); see there.
name: estimate_moving_filter
policy: scripted
ee_filter: kinematic
planner:
  estimate_mean: moving
trackers: [cpfrp]
ee_noise:
  - [1, 5]
  - [2, 10]
keypoint_noise_px: [1, 3, 5]
trials: 60
seed: 30
n_particles: 2000
max_steps: 150
