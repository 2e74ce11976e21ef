# The middle row of Table I (1 mm / 5 deg end-effector noise) with keypoints from the learned
# detector run on the rendered stereo pair (keypoints: detector; checkpoint
# regrasp_env/checkpoints/detector), as on the real robot: no noise added to the detections
# (keypoint_noise_px 0, the detector's own misses, swaps and offsets). Trackers: PF, cPFrp and
# cPFrp with the outlier-tolerant likelihood (cpfrp_robust). Compare with the same row of the
# paper grid (projected keypoints) and middle_rendered (segmentation keypoints).
name: middle_detector
policy: scripted
trackers: [pf, cpfrp, cpfrp_robust]
ee_noise:
  - [1, 5]
keypoint_noise_px: [0]
trials: 30
seed: 0
n_particles: 2000
max_steps: 150
keypoints: detector
