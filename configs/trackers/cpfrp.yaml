# cPFrp: the paper's constrained particle filter over the reparameterised grasp state
# s = (alpha, w, u, v) (Eq. (5)), initialised uniformly in the grasp box G, motion
# s <- clip(s + N(0, diag(motion_std^2)), G), stratified resampling, output = weighted mean state.
# Units: alpha rad, w = d^3 in m^3, u = theta / 2pi, v = (cos phi + 1) / 2; pixels (px).
method: cpfrp

n_particles: 2000           # particles (paper: 2000)
sigma_o: 3.0                # observation-model std (px)
resample_threshold: 0.5     # resample when N_eff < 0.5 N
resampling: stratified      # stratified (paper) | systematic | multinomial
recovery_loglik: -708.0     # re-draw from G when max(log w + log L) < this (float64 underflow)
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

# per-step std of (alpha, w, u, v): 1% of the default box ranges (pi, 7.21e-7 m^3, 0.5, 0.233).
# Scale these with the box if you change GraspBox.
motion_std: [0.0314, 7.21e-9, 0.005, 0.00233]

# Options beyond the paper (these values are the paper's cPFrp; cpfrp_tuned.yaml sets them):
move: gaussian              # gaussian (noise on every particle every frame) | resample_move (jitter only resampled duplicates)
move_scale: 0.5             # resample_move: jitter std / the particle set's std per parameter
move_min_std: 0.001         # resample_move: smallest jitter std, as a share of each parameter's range
noise_space: state          # noise on the state (alpha, w, u, v) | physical (alpha, d, theta, phi)
motion_std_params: [0.0314, 7.0e-5, 0.0314, 0.00785]   # gaussian move, physical space: std of (alpha rad, d m, theta rad, phi rad)
boundary: clip              # clip to G (piles particles on its faces) | reflect at the faces
reseed_fraction: 0.0        # share of particles redrawn from U(G) every frame (keeping their weights)
init_particles: 0           # particles drawn from U(G) at (re)initialisation, resampled to n_particles (0: n_particles)
