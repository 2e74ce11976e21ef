# The paper's cPFrp told the EE-detection noise, beside the paper's cPFrp and the tuned one:
# which part of the tuned configuration lifts Table I's rows with raw EE detections. cpfrp:told
# is configs/trackers/cpfrp.yaml with one change, its likelihood marginalising the EE noise of
# each cell (ee_pos_noise_m, ee_rot_noise_rad, with the floor ee_noise_floor on sigma_o;
# trackers/config.py); cpfrp_tuned is told both noises and has the options beyond the paper.
# The row tests (McNemar) are cpfrp against cpfrp:told. Table I's seeds, and 100 fresh trials
# per cell (docs/results/ee_noise_term.md):
#   python scripts/evaluate.py --grid ee_noise_term --out runs/ee_noise_term --jobs 2
#   python scripts/evaluate.py --grid ee_noise_term --episodes 100 --seed 400 --out runs/ee_noise_term_fresh --jobs 2
name: ee_noise_term
trackers: [cpfrp, "cpfrp:told", cpfrp_tuned]
