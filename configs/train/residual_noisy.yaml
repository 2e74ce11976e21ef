# The committed learned policy (policies/checkpoints/residual_noisy): the pipeline of
# residual.yaml, every episode (demonstrations, TD3, evaluations) in one of the variants below,
# drawn from its seed: the trackers of the paper's Table I (PF, cPFrp) at the three end-effector
# noise levels and three keypoint noise levels, plus the oracle at the three end-effector noise
# levels, and six with the kinematically filtered EE detections (--ee-filter kinematic: the
# oracle, PF and cPFrp at 3 px, both EE-noise levels). Each variant sets a tracker and env_kwargs
# over the ones here.
#   python scripts/train.py --config configs/train/residual_noisy.yaml --out policies/checkpoints/residual_noisy --overwrite
default:
  tracker: cpfrp
  variants:
    - {tracker: oracle, env_kwargs: {ee_pos_noise_m: 0.0, ee_rot_noise_rad: 0.0}}
    - {tracker: oracle, env_kwargs: {ee_pos_noise_m: 0.001, ee_rot_noise_rad: 0.0872665}}
    - {tracker: oracle, env_kwargs: {ee_pos_noise_m: 0.002, ee_rot_noise_rad: 0.1745329}}
    - {tracker: cpfrp, env_kwargs: {keypoint_noise_px: 1.0}}
    - {tracker: cpfrp, env_kwargs: {keypoint_noise_px: 3.0}}
    - {tracker: cpfrp, env_kwargs: {keypoint_noise_px: 5.0}}
    - {tracker: cpfrp, env_kwargs: {keypoint_noise_px: 1.0, ee_pos_noise_m: 0.001, ee_rot_noise_rad: 0.0872665}}
    - {tracker: cpfrp, env_kwargs: {keypoint_noise_px: 3.0, ee_pos_noise_m: 0.001, ee_rot_noise_rad: 0.0872665}}
    - {tracker: cpfrp, env_kwargs: {keypoint_noise_px: 5.0, ee_pos_noise_m: 0.001, ee_rot_noise_rad: 0.0872665}}
    - {tracker: cpfrp, env_kwargs: {keypoint_noise_px: 1.0, ee_pos_noise_m: 0.002, ee_rot_noise_rad: 0.1745329}}
    - {tracker: cpfrp, env_kwargs: {keypoint_noise_px: 3.0, ee_pos_noise_m: 0.002, ee_rot_noise_rad: 0.1745329}}
    - {tracker: cpfrp, env_kwargs: {keypoint_noise_px: 5.0, ee_pos_noise_m: 0.002, ee_rot_noise_rad: 0.1745329}}
    - {tracker: pf, env_kwargs: {keypoint_noise_px: 1.0}}
    - {tracker: pf, env_kwargs: {keypoint_noise_px: 3.0}}
    - {tracker: pf, env_kwargs: {keypoint_noise_px: 5.0}}
    - {tracker: pf, env_kwargs: {keypoint_noise_px: 1.0, ee_pos_noise_m: 0.001, ee_rot_noise_rad: 0.0872665}}
    - {tracker: pf, env_kwargs: {keypoint_noise_px: 3.0, ee_pos_noise_m: 0.001, ee_rot_noise_rad: 0.0872665}}
    - {tracker: pf, env_kwargs: {keypoint_noise_px: 5.0, ee_pos_noise_m: 0.001, ee_rot_noise_rad: 0.0872665}}
    - {tracker: pf, env_kwargs: {keypoint_noise_px: 1.0, ee_pos_noise_m: 0.002, ee_rot_noise_rad: 0.1745329}}
    - {tracker: pf, env_kwargs: {keypoint_noise_px: 3.0, ee_pos_noise_m: 0.002, ee_rot_noise_rad: 0.1745329}}
    - {tracker: pf, env_kwargs: {keypoint_noise_px: 5.0, ee_pos_noise_m: 0.002, ee_rot_noise_rad: 0.1745329}}
    - {tracker: oracle, env_kwargs: {ee_pos_noise_m: 0.001, ee_rot_noise_rad: 0.0872665, ee_filter: kinematic}}
    - {tracker: oracle, env_kwargs: {ee_pos_noise_m: 0.002, ee_rot_noise_rad: 0.1745329, ee_filter: kinematic}}
    - {tracker: cpfrp, env_kwargs: {keypoint_noise_px: 3.0, ee_pos_noise_m: 0.001, ee_rot_noise_rad: 0.0872665, ee_filter: kinematic}}
    - {tracker: cpfrp, env_kwargs: {keypoint_noise_px: 3.0, ee_pos_noise_m: 0.002, ee_rot_noise_rad: 0.1745329, ee_filter: kinematic}}
    - {tracker: pf, env_kwargs: {keypoint_noise_px: 3.0, ee_pos_noise_m: 0.001, ee_rot_noise_rad: 0.0872665, ee_filter: kinematic}}
    - {tracker: pf, env_kwargs: {keypoint_noise_px: 3.0, ee_pos_noise_m: 0.002, ee_rot_noise_rad: 0.1745329, ee_filter: kinematic}}

NeedleRegrasp-v0: {}
