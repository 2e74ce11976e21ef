# Training recipe of the needle-keypoint detector (keypoints="detector"): the fields of
# regrasp_env.detector_training.DetectorTrainConfig, equal to its defaults (a test checks this).
# The committed checkpoint regrasp_env/checkpoints/detector/ was trained with them:
#   python scripts/train_detector.py --out regrasp_env/checkpoints/detector --overwrite
n_train: 4000
n_val: 200
train_seed: 100000
val_seed: 200000
seed: 0
epochs: 20
batch_size: 16
crop: 128
random_crop_prob: 0.15
randomize_prob: 0.75
photometric_prob: 0.75
learning_rate: 0.003
weight_decay: 0.0001
focal_beta: 2.0
torch_threads: 1
thresholds:
- 0.2
- 0.25
- 0.3
- 0.35
- 0.4
- 0.45
- 0.5
- 0.55
- 0.6
- 0.7
net:
  channels:
  - 16
  - 32
  - 64
  - 96
  n_keypoints: 5
  sigma: 1.0
  threshold: 0.5
  arc_fit: true
  arc_fit_confidence: 0.2
  arc_radius_over_baseline: 1.08
  stereo_check_px: null
  threads: 1
scenes:
  psm1_move_prob: 0.7
  psm1_shift: 0.008
  psm1_turn: 0.4363323129985824
  psm2_near_prob: 0.6
  psm2_retreat:
  - 0.0
  - 0.012
  psm2_phi:
  - 0.3490658503988659
  - 2.792526803190927
  psm2_home_shift: 0.006
  psm2_tries: 8
  jaw_open: 0.6981317007977318
  hide_tools_prob: 0.1
appearance:
  light_xy: 1.0
  light_z:
  - -1.5
  - -0.3
  ambient:
  - 0.35
  - 0.85
  diffuse:
  - 0.1
  - 0.6
  specular:
  - 0.0
  - 0.4
  light_tint: 0.15
  background_low:
  - 40.0
  - 8.0
  - 8.0
  background_high:
  - 210.0
  - 120.0
  - 120.0
  background_any_prob: 0.2
  texture_amplitude: 40.0
  texture_cells:
  - 3.0
  - 24.0
  needle_gray:
  - 0.3
  - 1.0
  needle_tint: 0.15
  tool_gain:
  - 0.5
  - 1.3
  tool_tint: 0.1
  blur_prob: 0.5
  blur_sigma:
  - 0.3
  - 1.2
  noise_std:
  - 0.0
  - 8.0
  gain:
  - 0.75
  - 1.25
  gamma:
  - 0.8
  - 1.25
