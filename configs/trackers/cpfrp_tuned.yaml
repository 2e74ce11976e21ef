# cPFrp tuned: the paper's constrained particle filter (the same implementation as cpfrp.yaml)
# with the options beyond the paper set to the best values found on the tracking experiment
# (scripts/track.py protocol: 20 trials x 100 steps, 2000 particles). A named configuration:
# make_tracker("cpfrp_tuned"), gym.make("NeedleRegrasp-v0", tracker="cpfrp_tuned").
# What each option fixes: trackers/constrained.py (module docstring) and trackers/config.py.
method: cpfrp

n_particles: 2000           # particles (paper: 2000)
sigma_o: 3.0                # observation-model std (px)
resample_threshold: 0.5     # resample when N_eff < 0.5 N
resampling: stratified      # stratified (paper) | systematic | multinomial
recovery_loglik: -708.0     # re-draw from G when max(log w + log L) < this (float64 underflow)
lost_loglik_per_point: -18.0  # lost when the best particle explains the keypoints worse than this per point (6 sigma_o)
lost_drop: 2.0              # ... or this far below its median since the last (re)initialisation (cpfrp.yaml: 10)
lost_patience: 2            # consecutive lost frames before re-initialising (0 disables; cpfrp.yaml: 3)
feasible_pos_tol: 0.0005    # contact tolerance (m) of the `feasible` flag (always true here)
feasible_rot_tol: 0.0873    # contact tolerance (rad) of the `feasible` flag
sigma_o_mode: auto          # fixed (sigma_o, the paper) | keypoint_noise (told, below) | online (residuals) | auto (told, else online)
keypoint_noise_px: null     # keypoint noise (px) the tracker is told about (sigma_o_mode keypoint_noise)
sigma_o_min: 0.5            # lower bound (px) of a told or estimated sigma_o
sigma_o_window: 20          # frames in the online sigma_o estimate (median of mean square residuals)
ee_pos_noise_m: 0.0         # EE-detection position noise (m) the tracker is told about (> 0: marginalised; cPFrp, cHFrp)
ee_rot_noise_rad: 0.0       # EE-detection rotation noise (rad, about the jaw axis) the tracker is told about
ee_noise_floor: 3.0         # with told EE noise: sigma_o >= this x s^2 / R (s, R: image sizes of the told position noise and the needle radius)
outlier_fraction: 0.0       # share of keypoint detections taken as outliers (Gaussian-plus-uniform likelihood per point; 0: the paper's Gaussian)

# per-step std of (alpha, w, u, v): 1% of the default box ranges (pi, 7.21e-7 m^3, 0.5, 0.233).
# Scale these with the box if you change GraspBox.
motion_std: [0.0314, 7.21e-9, 0.005, 0.00233]

# Options beyond the paper (tuned):
move: resample_move         # gaussian (noise on every particle every frame) | resample_move (jitter only resampled duplicates)
move_scale: 0.3             # resample_move: jitter std / the particle set's std per parameter
move_min_std: 0.001         # resample_move: smallest jitter std, as a share of each parameter's range
noise_space: physical       # noise on the state (alpha, w, u, v) | physical (alpha, d, theta, phi)
motion_std_params: [0.0314, 7.0e-5, 0.0314, 0.00785]   # gaussian move, physical space: std of (alpha rad, d m, theta rad, phi rad)
boundary: reflect           # clip to G (piles particles on its faces) | reflect at the faces
reseed_fraction: 0.0        # share of particles redrawn from U(G) every frame (keeping their weights)
init_particles: 100000      # particles drawn from U(G) at (re)initialisation, resampled to n_particles (0: n_particles)
