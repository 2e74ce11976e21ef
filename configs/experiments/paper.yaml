# The paper's Table I grid: trackers x end-effector noise x keypoint noise x trials.
# Edit a copy and pass it with: python scripts/evaluate.py --grid my_grid.yaml --out runs/mine
# Keys left out take their defaults (experiments.grid.Grid); this file equals them (a test says so).
name: paper
policy: learned            # learned (policies/checkpoints/residual_noisy), scripted, or a
                           # checkpoint path
trackers: [pf, cpfrp]      # names, or paths to configs in configs/trackers/
# ee_noise ((sigma_ep [mm], sigma_eo [deg]) pairs) and keypoint_noise_px (sigma_n values) are
# left out: they are the paper's levels, written once in regrasp_env/noise.py
# (PAPER_EE_NOISE_MM_DEG, PAPER_KEYPOINT_NOISE_PX). To choose others, write e.g.
#   ee_noise: [[0.5, 2]]
#   keypoint_noise_px: [1, 3]
trials: 30                 # trial i uses seed `seed + i` in every cell (paired)
seed: 0
n_particles: 2000
max_steps: 150
needle_radius_mm: 5.4      # the paper's simulated needle; its real ones are 7 and 11.5 mm
