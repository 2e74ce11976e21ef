# cHFrp: histogram filter over n_particles fixed states drawn uniformly in the grasp box G at
# reset; predict = Gaussian transition kernel between the fixed states in normalised box units
# (G mapped to the unit hypercube); output = weighted mean state.
method: chfrp

n_particles: 2000           # fixed states (paper: 2000)
sigma_o: 3.0                # observation-model std (px)
recovery_loglik: -708.0     # reset to uniform weights when max(log w + log L) < this
lost_loglik_per_point: -18.0  # lost when the best particle explains the keypoints worse than this per point (6 sigma_o)
lost_drop: 10.0             # ... or when it falls this far below its median since the last (re)initialisation
lost_patience: 3            # consecutive lost frames before re-initialising (0 disables)
feasible_pos_tol: 0.0005    # contact tolerance (m) of the `feasible` flag (always true here)
feasible_rot_tol: 0.0873    # contact tolerance (rad) of the `feasible` flag
sigma_o_mode: fixed         # fixed (sigma_o, the paper) | keypoint_noise (told, below) | online (residuals) | auto (told, else online)
keypoint_noise_px: null     # keypoint noise (px) the tracker is told about (sigma_o_mode keypoint_noise)
sigma_o_min: 0.5            # lower bound (px) of a told or estimated sigma_o
sigma_o_window: 20          # frames in the online sigma_o estimate (median of mean square residuals)
ee_pos_noise_m: 0.0         # EE-detection position noise (m) the tracker is told about (> 0: marginalised; cPFrp, cHFrp)
ee_rot_noise_rad: 0.0       # EE-detection rotation noise (rad, about the jaw axis) the tracker is told about
ee_noise_floor: 3.0         # with told EE noise: sigma_o >= this x s^2 / R (s, R: image sizes of the told position noise and the needle radius)
outlier_fraction: 0.0       # share of keypoint detections taken as outliers (Gaussian-plus-uniform likelihood per point; 0: the paper's Gaussian)

kernel_std: 0.05            # transition-kernel std (normalised box units)
kernel_cutoff: 3.0          # truncate the kernel at this many stds (sparse matrix)
