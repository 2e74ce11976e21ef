# Unconstrained pose-state particle filter (the paper's baseline "PF").
# State: needle pose in the camera frame. Motion: the detected end-effector motion since the
# previous frame, plus the Gaussian noise below. Init: around a stereo reconstruction.
# Units: metres, radians, pixels (px). Loaded by trackers.config.load_config / make_tracker.
method: pf

n_particles: 2000           # particles (paper: 2000)
sigma_o: 3.0                # observation-model std (px) for tail/tip and points-to-ellipse residuals
resample_threshold: 0.5     # resample when N_eff < 0.5 N
resampling: stratified      # stratified (paper) | systematic | multinomial
recovery_loglik: -708.0     # re-initialise when max(log w + log L) < this (float64 underflow)
lost_loglik_per_point: -18.0  # lost when the best particle explains the keypoints worse than this per point (6 sigma_o)
lost_drop: 10.0             # ... or when it falls this far below its median since the last (re)initialisation
lost_patience: 3            # consecutive lost frames before re-initialising (0 disables)
feasible_pos_tol: 0.0005    # contact tolerance (m) used for the estimate's `feasible` flag
feasible_rot_tol: 0.0873    # contact tolerance (rad, 5 deg) used for the `feasible` flag
sigma_o_mode: fixed         # fixed (sigma_o, the paper) | keypoint_noise (told, below) | online (residuals) | auto (told, else online)
keypoint_noise_px: null     # keypoint noise (px) the tracker is told about (sigma_o_mode keypoint_noise)
sigma_o_min: 0.5            # lower bound (px) of a told or estimated sigma_o
sigma_o_window: 20          # frames in the online sigma_o estimate (median of mean square residuals)
ee_pos_noise_m: 0.0         # EE-detection position noise (m) the tracker is told about (> 0: marginalised; cPFrp, cHFrp)
ee_rot_noise_rad: 0.0       # EE-detection rotation noise (rad, about the jaw axis) the tracker is told about
ee_noise_floor: 3.0         # with told EE noise: sigma_o >= this x s^2 / R (s, R: image sizes of the told position noise and the needle radius)
outlier_fraction: 0.0       # share of keypoint detections taken as outliers (Gaussian-plus-uniform likelihood per point; 0: the paper's Gaussian)

motion_pos_std: 0.0005      # per-step position noise (m), added after the EE motion
motion_rot_std: 0.03        # per-step rotation noise (rad), body frame, about the needle centre
init_pos_std: 0.003         # initial spread (m) around the stereo reconstruction
init_rot_std: 0.3           # initial spread (rad) around the stereo reconstruction
init_fit: reprojection      # stereo reconstruction: reprojection (least squares on the pixels, from the Kabsch fit) | kabsch (rigid fit to the triangulated points)
