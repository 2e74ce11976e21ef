# The middle row of Table I (1 mm / 5 deg end-effector noise) with keypoints from the learned
# detector run on the rendered stereo pair (keypoints: detector; checkpoint
# regrasp_env/checkpoints/detector), as on the real robot: no noise added to the detections
# (keypoint_noise_px 0, the detector's own misses, swaps and offsets). Trackers: PF, cPFrp and
# cPFrp with the outlier-tolerant likelihood (cpfrp_robust, untold like the other two, so only the
# likelihood differs from cpfrp). Compare with the same grid with --keypoints projected and
# --keypoints rendered (docs/results/middle_detector.md).
name: middle_detector
policy: scripted
trackers: [pf, cpfrp, "cpfrp_robust:untold"]
ee_noise:
  - [1, 5]
keypoint_noise_px: [0]
trials: 30
seed: 0
n_particles: 2000
max_steps: 150
keypoints: detector
