# cPFrj: pose-state particle filter (as PF) whose motion-model outputs are rejection-sampled
# until feasible (grasp projection in G and contact within the tolerances below).
method: cpfrj

n_particles: 2000           # particles (paper: 2000)
sigma_o: 3.0                # observation-model std (px)
resample_threshold: 0.5     # resample when N_eff < 0.5 N
resampling: stratified      # stratified | systematic | multinomial
recovery_loglik: -708.0     # re-initialise when max(log w + log L) < this
lost_loglik_per_point: -18.0  # lost when the best particle explains the keypoints worse than this per point (6 sigma_o)
lost_drop: 10.0             # ... or when it falls this far below its median since the last (re)initialisation
lost_patience: 3            # consecutive lost frames before re-initialising (0 disables)
feasible_pos_tol: 0.0005    # acceptance: EE pivot within 0.5 mm of its grasp projection
feasible_rot_tol: 0.0873    # acceptance: EE rotation within 5 deg of its grasp projection
sigma_o_mode: fixed         # fixed (sigma_o, the paper) | keypoint_noise (told, below) | online (residuals) | auto (told, else online)
keypoint_noise_px: null     # keypoint noise (px) the tracker is told about (sigma_o_mode keypoint_noise)
sigma_o_min: 0.5            # lower bound (px) of a told or estimated sigma_o
sigma_o_window: 20          # frames in the online sigma_o estimate (median of mean square residuals)
ee_pos_noise_m: 0.0         # EE-detection position noise (m) the tracker is told about (> 0: marginalised; cPFrp, cHFrp)
ee_rot_noise_rad: 0.0       # EE-detection rotation noise (rad, about the jaw axis) the tracker is told about
ee_noise_floor: 3.0         # with told EE noise: sigma_o >= this x s^2 / R (s, R: image sizes of the told position noise and the needle radius)
outlier_fraction: 0.0       # share of keypoint detections taken as outliers (Gaussian-plus-uniform likelihood per point; 0: the paper's Gaussian)

motion_pos_std: 0.0005      # per-step position noise (m)
motion_rot_std: 0.03        # per-step rotation noise (rad)
init_pos_std: 0.003         # proposal spread (m) at (re-)initialisation
init_rot_std: 0.3           # proposal spread (rad) at (re-)initialisation
init_fit: reprojection      # stereo reconstruction: reprojection (least squares on the pixels, from the Kabsch fit) | kabsch (rigid fit to the triangulated points)
max_rounds: 20              # rejection rounds per step; still infeasible -> noise-free prediction
copies_per_round: 1         # minimum proposals per still-infeasible particle in each round
init_rounds: 50             # rejection rounds (of n_particles proposals) at initialisation
