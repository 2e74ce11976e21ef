# Table I with the tuned cPFrp (configs/trackers/cpfrp_tuned.yaml) beside PF: the paper's grid
# (configs/experiments/paper.yaml) with cpfrp_tuned in place of the paper's cPFrp. A named
# configuration is told each cell's noise (sigma_o from the keypoint noise, the EE noise
# marginalised); write cpfrp_tuned:untold for one that is not.
#   python scripts/evaluate.py --grid paper_tuned --out runs/paper_tuned --jobs 2
name: paper_tuned
trackers: [pf, cpfrp_tuned]
