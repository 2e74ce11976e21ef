# The middle row of Table I (1 mm / 5 deg end-effector noise) with keypoints taken from the
# rendered images (keypoints: rendered); compare with the same row of the paper grid.
name: middle_rendered
policy: scripted
trackers: [pf, cpfrp]
ee_noise:
  - [1, 5]
keypoint_noise_px: [1, 2, 3, 4, 5]
trials: 30
seed: 0
n_particles: 2000
max_steps: 150
keypoints: rendered
