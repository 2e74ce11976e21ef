"""Experiments on NeedleRegrasp-v0: evaluation grids (Table I), the tracking experiment and the
tolerance curve, as importable library code; ``scripts/`` holds their command lines."""
