"""A needle that slips in the gripper is re-acquired: the lost detector re-initialises cPFrp."""

import numpy as np
import pytest

from experiments.tracking import record_sequence, run_tracker


@pytest.mark.slow
def test_cpfrp_reinitialises_after_a_slip_and_not_without():
    slip = 20
    reinit_after_slip, reacquired, spurious = 0, 0, 0
    for seed in range(6):
        rec = record_sequence(seed, 60, 1.0, 0.0, 0.0, slip_step=slip)
        rows = run_tracker("cpfrp", rec, seed, None)
        if any(r["recovered"] for r in rows[slip:slip + 8]):
            reinit_after_slip += 1
        end = rows[-10:]
        if (np.median([r["rel_pos_mm"] for r in end]) < 1.0
                and np.median([r["rel_rot_deg"] for r in end]) < 8.0):
            reacquired += 1
        rec = record_sequence(seed, 60, 1.0, 0.0, 0.0)
        rows = run_tracker("cpfrp", rec, seed, None)
        spurious += sum(r["recovered"] for r in rows[1:])
    assert spurious == 0
    assert reinit_after_slip >= 2
    assert reacquired >= 3
