# The paper's Table I grid: trackers x end-effector noise x keypoint noise x trials.
# Edit a copy and pass it with: python scripts/evaluate.py --grid my_grid.yaml --out runs/mine
name: paper
policy: learned            # learned (policies/checkpoints/td3_her_noisy), scripted, or a
                           # checkpoint path
trackers: [pf, cpfrp]      # names, or paths to configs in configs/trackers/
ee_noise:                  # (sigma_ep [mm], sigma_eo [deg])
  - [0, 0]
  - [1, 5]
  - [2, 10]
keypoint_noise_px: [1, 2, 3, 4, 5]   # sigma_n
trials: 30                 # trial i uses seed `seed + i` in every cell (paired)
seed: 0
n_particles: 2000
max_steps: 150
