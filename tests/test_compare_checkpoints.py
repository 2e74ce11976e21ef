"""The checkpoint comparison's command line (experiments.cli.compare_checkpoints) and
policies.training.compare: bad input is one line and exit code 2; a checkpoint against itself gains
and loses nothing; the report's counts and McNemar p on hand-made episodes; worker processes give
the episodes one process gives; Ctrl-C reports the episodes that ended."""

import csv
import pathlib

import pytest

from experiments.cli import compare_checkpoints as compare_cli
from policies.learned import DEFAULT_CHECKPOINT
from policies.training import compare, load_train_config

ROOT = pathlib.Path(__file__).resolve().parent.parent
TINY = ROOT / "configs" / "train" / "tiny.yaml"


def cli(argv):
    return compare_cli.main(argv)


def _bad(tmp_path):
    no_config = tmp_path / "run"
    no_config.mkdir()
    (no_config / "model.zip").write_bytes(DEFAULT_CHECKPOINT.read_bytes())
    not_zip = tmp_path / "junk.zip"
    not_zip.write_text("not a checkpoint")
    ok = str(DEFAULT_CHECKPOINT)
    return {
        "missing": ([str(tmp_path / "nope.zip")], ["nope.zip"]),
        "not_a_checkpoint": ([ok, str(not_zip), "--config", str(TINY)], ["junk.zip"]),
        "names": ([ok, ok, "--names", "a"], ["--names", "1 names for 2 checkpoints"]),
        "names_twice": ([ok, ok, "--names", "a,a"], ["--names", "a named twice"]),
        "episodes": ([ok, "--episodes", "0"], ["--episodes 0"]),
        "config_missing": ([ok, "--config", str(tmp_path / "c.yaml")], ["c.yaml", "no such"]),
        "no_config_beside": ([str(no_config)], ["config.yaml", "--config"]),
    }


@pytest.mark.parametrize("case", ["missing", "not_a_checkpoint", "names", "names_twice", "episodes",
                                  "config_missing", "no_config_beside"])
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, case):
    argv, needles = _bad(tmp_path)[case]
    out = tmp_path / "out"
    assert cli([*argv, "--no-progress", "--out", str(out)]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), captured.err
    for needle in needles:
        assert needle in err[0]
    assert captured.out == "" and not out.exists()


def test_an_out_that_is_a_file_is_refused_before_any_episode(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(compare, "run_paired", lambda *a, **k: pytest.fail("episodes ran"))
    out = tmp_path / "notes.txt"
    out.write_text("the user's")
    assert cli([str(DEFAULT_CHECKPOINT), "--no-progress", "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"error: output directory {out}: {out} exists and is not a directory"]
    assert out.read_text() == "the user's"


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_config_the_environment_refuses_is_one_line(tmp_path, capsys, jobs):
    bad = tmp_path / "bad.yaml"
    bad.write_text("default:\n  env_kwargs: {bogus_option: 1}\n")
    code = cli([str(DEFAULT_CHECKPOINT), "--config", str(bad), "--episodes", "2", "--jobs",
                str(jobs), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "bad.yaml" in err[0] and "bogus_option" in err[0]


def _episodes(rows):
    return [compare.Episode(seed=i, variant=v, success=s, reason=tuple("" if x else "missed"
                                                                       for x in s),
                            steps=st) for i, (v, s, st) in enumerate(rows)]


def test_report_counts_and_mcnemar_on_hand_made_episodes():
    """Six episodes only the second succeeds in, none the reverse: p = 2 * 0.5**6; the step
    difference is over the episodes both succeed in only."""
    rows = ([(0, (False, True), (150, 60))] * 6 + [(1, (True, True), (70, 80))] * 2
            + [(1, (False, False), (150, 150))] * 2)
    specs = [("oracle", {"ee_pos_noise_m": 0.0}), ("cpfrp", {"keypoint_noise_px": 3.0})]
    text = compare.report(_episodes(rows), ["bc", "rl"], specs)
    assert "| bc | 2/10 | 0.200 |" in text and "| rl | 8/10 | 0.800 |" in text
    assert f"| rl | 6 | 0 | {2 * 0.5 ** 6:.3g} | +10.00 over 2 |" in text
    assert "| oracle ee_pos_noise_m=0.0 | 6 | 0 | 6 |" in text
    assert "| cpfrp keypoint_noise_px=3.0 | 4 | 2 | 2 |" in text
    assert "missed 8" in text and "missed 2" in text


def test_a_checkpoint_against_itself_gains_and_loses_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli([str(DEFAULT_CHECKPOINT), str(DEFAULT_CHECKPOINT), "--names", "a,b",
                "--config", str(TINY), "--episodes", "2", "--seed", "5", "--no-progress",
                "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| b | 0 | 0 | 1 | +0.00 over" in text
    assert (out / "compare.md").read_text() == text
    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["seed"]) for r in rows] == [5, 6]
    for r in rows:
        assert (r["a_success"], r["a_steps"]) == (r["b_success"], r["b_steps"])


@pytest.mark.slow
def test_learned_names_the_committed_checkpoint_and_its_conditions(tmp_path, capsys,
                                                                   monkeypatch):
    """``learned`` is the committed run directory (its config.yaml the default conditions, its
    name in the report ``learned``), from any working directory."""
    seen = {}

    def record(checkpoints, cfg, seeds, **kwargs):
        seen.update(checkpoints=list(checkpoints), cfg=cfg, seeds=list(seeds))
        return []

    monkeypatch.setattr(compare, "run_paired", record)
    monkeypatch.chdir(tmp_path)
    assert cli(["learned", str(DEFAULT_CHECKPOINT), "--episodes", "3", "--no-progress"]) == 0
    assert seen["checkpoints"] == [str(DEFAULT_CHECKPOINT.parent), str(DEFAULT_CHECKPOINT)]
    assert seen["cfg"] == load_train_config(DEFAULT_CHECKPOINT.parent / "config.yaml")
    assert "Paired evaluation: learned, residual_noisy/model" in capsys.readouterr().out
    (tmp_path / "learned").mkdir()                # a directory of the user's of that name wins
    assert cli(["learned", "--episodes", "1", "--no-progress"]) == 2
    assert "no config.yaml beside learned" in capsys.readouterr().err


def test_worker_processes_give_the_episodes_of_one_process():
    """On the committed checkpoint's own conditions (a mixture: its config, with read-only
    mappings, passes to the workers)."""
    cfg = load_train_config(DEFAULT_CHECKPOINT.parent / "config.yaml").replace(
        max_episode_steps=40)
    assert cfg.variants
    seeds = [3, 4, 5]
    one = compare.run_paired([DEFAULT_CHECKPOINT], cfg, seeds, jobs=1)
    two = compare.run_paired([DEFAULT_CHECKPOINT], cfg, seeds, jobs=2)
    assert one == two and [e.seed for e in two] == seeds


def test_interrupt_reports_the_episodes_that_ended(monkeypatch, capsys):
    real = compare._run

    def run(seed):
        if seed == 12:
            raise KeyboardInterrupt
        return real(seed)

    monkeypatch.setattr(compare, "_run", run)
    code = cli([str(DEFAULT_CHECKPOINT), "--config", str(TINY), "--episodes", "5", "--seed",
                "10", "--no-progress"])
    assert code == 130
    text = capsys.readouterr().out
    assert "interrupted after 2 of 5 episodes" in text
    assert "2 episodes, the same for every checkpoint (seeds 10..11)" in text
