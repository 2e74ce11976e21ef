"""Where the episodes failed (experiments.failures) on crafted records, the policies' status and
the records' new fields from a real episode."""

import gymnasium as gym

import regrasp_env  # noqa: F401
from experiments.failures import failure_report, row_summary
from experiments.grid import Grid, task_key
from experiments.runner import run_task
from policies import load_policy
from policies.scripted import PHASES


def _grid(**kw):
    return Grid(trackers=("pf", "cpfrp"), ee_noise=[[0, 0], [2, 10]], keypoint_noise_px=[1, 3],
                trials=2, name="g", **kw)


def _records(grid, outcome):
    """``outcome(task) -> (success, reason, phase, failed_clamps, detail)``."""
    out = {}
    for t in grid.tasks():
        ok, reason, phase, clamps, detail = outcome(t)
        rec = {**t, "success": ok, "failure_reason": reason, "steps": 10, "ms_per_step": 1.0}
        if phase is not None:
            rec.update(policy_phase=phase, failed_clamps=clamps)
        if not ok:
            rec["failure_detail"] = detail
        out[task_key(t)] = rec
    return out


def _outcome(t):
    # per row and tracker: 4 episodes (2 px levels x 2 trials)
    if t["tracker"] == "oracle":
        return True, None, "release", 0, None
    if t["tracker"] == "cpfrp":
        if t["trial"] == 0:
            return True, None, "release", 1 if t["keypoint_noise_px"] == 1 else 0, None
        return False, "collision", "insert", 0, "psm2 finger in the wire"
    # pf: trial 0 collides tool against tool while approaching; trial 1 misses after 2 retries
    if t["trial"] == 0:
        return False, "collision", "approach", 0, "the tools touch"
    return False, "missed", "hold", 2, None


def test_counts_phases_retries_and_tool_contacts_by_hand():
    grid = _grid(ee_filter="kinematic")
    md = failure_report(grid, _records(grid, _outcome))
    assert md.splitlines()[0] == ("# Where the episodes failed: g (policy learned, EE filter "
                                  "kinematic, 2 trials per cell, paired seeds 0..1)")
    # each row: pf 0/4, 2 tool collisions approaching, 2 misses in hold on a retry; cpfrp 2/4,
    # one of them on a retry (the 1 px trial 0), 2 collisions inserting; oracle 2/2
    assert md.count("| pf | 0/4 | 2: hold 2; 2 on a retry | 2: approach 2 | 0 | 0 | 0 |") == 2
    assert md.count("| cpfrp | 2/4 (1 on a retry) | 0 | 2: insert 2 | 0 | 0 | 0 |") == 2
    assert md.count("| oracle | 2/2 | 0 | 0 | 0 | 0 | 0 |") == 2
    assert md.count("Collisions of tool against tool (the rest: a finger in the wire): "
                    "pf 2.") == 2


def test_records_without_a_phase_are_unrecorded_and_phases_sort_by_count():
    recs = [{"success": False, "failure_reason": "collision"},
            {"success": False, "failure_reason": "collision", "policy_phase": "insert",
             "failed_clamps": 0},
            {"success": False, "failure_reason": "collision", "policy_phase": "insert",
             "failed_clamps": 1},
            {"success": False, "failure_reason": None},          # a timeout without a reason
            {"success": True, "failure_reason": None}]
    s = row_summary(recs)
    assert (s["n"], s["successes"], s["retry_successes"]) == (5, 1, 0)
    assert sorted(s["reasons"]) == ["collision", "timeout"]
    grid = Grid(trackers=("pf",), ee_noise=[[0, 0]], keypoint_noise_px=[1], trials=5,
                oracle_row=False)
    records = {("pf", 0.0, 0.0, 1.0, i): r for i, r in enumerate(recs)}
    md = failure_report(grid, records)
    assert "| pf | 1/5 | 0 | 3: insert 2, unrecorded 1; 1 on a retry | 0 | 1: unrecorded 1 | 0 |" \
        in md
    assert "| oracle" not in md


def test_planner_status_follows_its_phase_and_rejected_clamps():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    planner = load_policy("scripted", env)
    planner.reset()
    assert planner.status() == {"phase": "settle", "failed_clamps": 0}
    planner._fail("shut")            # what the verification does when the jaw shut through
    assert planner.status() == {"phase": "reopen", "failed_clamps": 1}
    planner.reset()
    assert planner.status()["failed_clamps"] == 0


def test_run_task_records_where_a_short_episode_ended():
    # 5 steps cannot finish a handover (the far pre-grasp alone is 15 mm away): a timeout,
    # no contact detail, no clamp attempted, in one of the planner's phases before the clamp
    task = {"tracker_spec": "oracle", "tracker": "oracle", "keypoint_noise_px": 1.0,
            "ee_pos_noise_mm": 0.0, "ee_rot_noise_deg": 0.0, "max_steps": 5,
            "needle_radius_mm": 5.4, "n_particles": None, "keypoints": "projected",
            "ee_filter": "none", "policy": "scripted", "seed": 0, "trial": 0}
    rec = run_task(task)
    assert rec["success"] is False and rec["failure_reason"] == "timeout"
    assert rec["failure_detail"] is None and rec["failed_clamps"] == 0
    assert rec["policy_phase"] in PHASES[:3]


def test_error_at_the_grasp_by_outcome_worked_out_by_hand():
    """Medians of the needle's error relative to PSM1 per outcome (odd and even counts), the
    most frequent failure first, records without the error left out, and no line for the
    oracle or for trackers that report no error."""
    from experiments.failures import error_summary

    def rec(ok, reason, pos, rot):
        return {"success": ok, "failure_reason": reason,
                "error_at_grasp": {"rel_pos_mm": pos, "rel_rot_deg": rot, "grasped": ok}}

    recs = [rec(True, None, 0.5, 4.0), rec(True, None, 1.5, 10.0), rec(True, None, 0.9, 6.0),
            rec(False, "collision", 2.0, 20.0), rec(False, "collision", 3.0, 40.0),
            rec(False, "missed", 1.2, 15.0), {"success": False, "failure_reason": "missed"}]
    assert error_summary(recs) == ("success 0.9 mm / 6 deg (3), collision 2.5 mm / 30 deg (2), "
                                   "missed 1.2 mm / 15 deg (1)")
    assert error_summary([{"success": True}]) == ""

    grid = _grid()
    records = _records(grid, _outcome)
    for r in records.values():
        if r["tracker"] == "cpfrp":
            r["error_at_grasp"] = {"rel_pos_mm": 1.0 if r["success"] else 3.0,
                                   "rel_rot_deg": 5.0 if r["success"] else 30.0}
    md = failure_report(grid, records)
    line = ("The tracker's error at the grasp (the needle relative to PSM1 when PSM2 first holds "
            "it, else at the episode's end; median position / rotation error, episodes): cpfrp: "
            "success 1.0 mm / 5 deg (2), collision 3.0 mm / 30 deg (2).")
    assert md.count(line) == 2
    assert "pf:" not in md and "oracle:" not in md
