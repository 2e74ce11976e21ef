# The scripted planner on the fixed rig and with the rig drawn anew at every reset (the arm
# bases and PSM2's parked tool pose; rig_fixed.yaml / rig_jitter.yaml: 10 mm per axis, 10 deg),
# cPFrp at 2 mm / 10 deg, fresh seeds 300..399 (used for no choice). The jitter draws the scenes
# from another stream, so the two are not paired. docs/results/rig.md:
#   python scripts/evaluate.py --grid rig_fixed --out runs/rig_fixed --jobs 2
#   python scripts/evaluate.py --grid rig_jitter --out runs/rig_jitter --jobs 2
name: rig_fixed
policy: scripted
trackers: [cpfrp]
ee_noise:
  - [2, 10]
keypoint_noise_px: [1, 3, 5]
trials: 100
seed: 300
n_particles: 2000
max_steps: 150
oracle_row: false
