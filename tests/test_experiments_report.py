"""The grid reports (experiments.report): cells from records, the paper's values beside ours, the
oracle row, failure reasons per row."""

import pytest

from experiments.grid import Grid, task_key
from experiments.report import PAPER_TABLE_I, markdown_table, paper_value, plot, summarize


def _records(grid, success):
    """Records of every task of ``grid``: ``success(task) -> bool``, failures 'collision'."""
    out = {}
    for t in grid.tasks():
        ok = success(t)
        out[task_key(t)] = {**t, "success": ok, "failure_reason": None if ok else "collision",
                            "steps": 10, "ms_per_step": 1.0}
    return out


def test_paper_values_are_the_papers_table_i():
    # spot checks against the paper's Table I (Sec. III-C)
    assert paper_value("cpfrp", 0.0, 0.0, 1.0) == 0.97
    assert paper_value("pf", 2.0, 10.0, 2.0) == 0.07
    assert paper_value("cpfrp", 2.0, 10.0, 5.0) == 0.73
    assert paper_value("cpfrp_tuned", 0.0, 0.0, 1.0) is None      # not the paper's tracker
    assert paper_value("cpfrp", 0.5, 2.0, 1.0) is None            # not the paper's noise
    assert paper_value("cpfrp", 0.0, 0.0, 1.5) is None
    assert all(len(v) == 5 and all(0 <= x <= 1 for x in v) for v in PAPER_TABLE_I.values())


def test_table_has_ours_and_the_papers_oracle_row_and_failures(tmp_path):
    grid = Grid(trackers=("pf", "cpfrp", "cpfrp_tuned"), ee_noise=[[0, 0], [2, 10]],
                keypoint_noise_px=[1, 3], trials=4)
    # cpfrp succeeds in trials 0-2, pf in trial 0 only, the oracle always
    rate = {"pf": 1, "cpfrp": 3, "cpfrp_tuned": 4, "oracle": 4}
    summary = summarize(grid, _records(grid, lambda t: t["trial"] < rate[t["tracker"]]))
    assert summary["labels"] == ["pf", "cpfrp", "cpfrp_tuned"]
    assert summary["cells"][("cpfrp", 2.0, 10.0, 3.0)]["rate"] == 0.75
    assert summary["oracle"][(2.0, 10.0)]["n"] == 4 and summary["oracle"][(2.0, 10.0)]["rate"] == 1
    md = markdown_table(grid, summary)
    assert "| cpfrp | 0.75 [0.30, 0.95] / 0.97 | 0.75 [0.30, 0.95] / 0.97 |" in md
    assert "| pf | 0.25 [0.05, 0.70] / 0.00 | 0.25 [0.05, 0.70] / 0.03 |" in md
    assert "| cpfrp_tuned | 1.00 [0.51, 1.00] | 1.00 [0.51, 1.00] |" in md    # no paper value
    assert md.count("| oracle (ceiling, any sigma_n) | 1.00 [0.51, 1.00] |") == 2
    # per row: 2 cells x 3 pf failures, 2 x 1 cpfrp failures
    assert md.count("Failures in this row: pf: collision 6; cpfrp: collision 2; "
                    "cpfrp_tuned: none; oracle: none.") == 2
    assert "the paper's Table I" in md
    plot(tmp_path / "s.png", grid, summary)
    assert (tmp_path / "s.png").stat().st_size > 1000


def test_no_oracle_row_and_no_paper_note_off_the_papers_grid():
    grid = Grid(trackers=("cpfrp_tuned",), ee_noise=[[0.5, 1]], keypoint_noise_px=[2],
                trials=2, oracle_row=False, name="mine")
    summary = summarize(grid, _records(grid, lambda t: True))
    md = markdown_table(grid, summary)
    assert "oracle" not in md and "paper" not in md and summary["oracle"] == {}


def test_missing_records_are_empty_cells():
    grid = Grid(trackers=("pf", "cpfrp"), ee_noise=[[0, 0]], keypoint_noise_px=[1], trials=2)
    summary = summarize(grid, {})
    assert summary["cells"][("pf", 0.0, 0.0, 1.0)]["n"] == 0
    assert "| pf | - / 0.90 | " in markdown_table(grid, summary).replace("|\n", "| \n")
    with pytest.raises(KeyError):
        summary["cells"][("pf", 0.0, 0.0, 2.0)]


def test_title_names_a_filter_or_keypoint_mode_other_than_the_default():
    def title(**kw):
        grid = Grid(trackers=("cpfrp",), ee_noise=[[0, 0]], keypoint_noise_px=[1], trials=1,
                    oracle_row=False, name="g", **kw)
        return markdown_table(grid, summarize(grid, _records(grid, lambda t: True))).split("\n")[0]

    assert title() == ("# Regrasp success rate: g (policy learned, 1 trials per cell, "
                       "paired seeds 0..0)")
    assert "EE filter kinematic" in title(ee_filter="kinematic")
    assert "keypoints rendered" in title(keypoints="rendered")
    assert "EE filter" not in title(keypoints="rendered")
