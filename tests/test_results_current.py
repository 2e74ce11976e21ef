"""The committed results were made by this version's environment: every report in docs/results
that carries a scene fingerprint (the Table I grids, the middle rows, the tracking reports) must
start its seeds from the scenes the environment resets them to now. A change to the scene
sampler (or anything else reset depends on) fails here until the reports are regenerated."""

import pathlib
import re

import pytest

from experiments.report import SCENES_LINE, scene_fingerprint, scenes_line
from regrasp_env.camera import StereoCamera
from regrasp_env.env import NeedleRegraspEnv

RESULTS = pathlib.Path(__file__).resolve().parent.parent / "docs" / "results"
PATTERN = re.compile(r"Initial scenes \(seeds (\d+)\.\.(\d+), needle radius ([0-9.]+) mm"
                     r"(?:, camera field of view ([0-9.]+) deg)?\): fingerprint `([0-9a-f]{16})`")


def _stamps():
    out = {}
    for path in sorted(RESULTS.glob("*.md")):
        for i, m in enumerate(PATTERN.finditer(path.read_text(encoding="utf-8"))):
            fov = None if m[4] is None else float(m[4])
            out[f"{path.name}#{i}"] = (int(m[1]), int(m[2]), float(m[3]), fov, m[5])
    return out


def _scenes(first, last, radius_mm, fov_deg=None):
    camera = None if fov_deg is None else StereoCamera.from_fov(fov_deg)
    env = NeedleRegraspEnv(needle_radius=radius_mm * 1e-3, camera=camera, info_level="full")
    scenes = {}
    for seed in range(first, last + 1):
        _, info = env.reset(seed=seed)
        scenes[seed] = {"grasp_state": list(info["true_grasp_state"]),
                        "alpha_goal": info["alpha_goal"]}
    env.close()
    return scenes


def test_the_stamp_is_the_reports_own_line():
    line = SCENES_LINE.format(first=0, last=29, radius=5.4, camera="",
                              fingerprint="0123456789abcdef")
    assert PATTERN.search(line)[4] is None
    scenes = _scenes(0, 1, 5.4, 65.0)
    m = PATTERN.search(scenes_line(scenes, 5.4, 65.0))
    assert m[4] == "65" and m[5] == scene_fingerprint(scenes)


def test_the_reports_are_stamped():
    stamped = {name.split("#")[0] for name in _stamps()}
    tables = sorted(p.name for p in RESULTS.glob("table1_*.md"))
    assert len(tables) == 8
    expected = set(tables) | {"tracking.md", "tracking_detector.md", "slip.md", "tolerance.md"}
    assert expected <= stamped, sorted(expected - stamped)


@pytest.mark.parametrize("name", sorted(_stamps()))
def test_committed_report_matches_the_current_environment(name):
    first, last, radius, fov, fingerprint = _stamps()[name]
    assert scene_fingerprint(_scenes(first, last, radius, fov)) == fingerprint, (
        f"docs/results/{name} was made with an environment that resets seeds {first}..{last} "
        "to other scenes: regenerate it with the command it names")


def test_fingerprint_sees_a_changed_scene_but_not_rounding():
    scenes = _scenes(0, 2, 5.4)
    fp = scene_fingerprint(scenes)
    assert scene_fingerprint(dict(reversed(list(scenes.items())))) == fp  # order-free
    nudged = {k: dict(v) for k, v in scenes.items()}
    nudged[1]["alpha_goal"] += 1e-13  # rounding noise
    assert scene_fingerprint(nudged) == fp
    nudged[1]["alpha_goal"] += 1e-6
    assert scene_fingerprint(nudged) != fp
    assert scene_fingerprint({0: scenes[0], 1: scenes[1]}) != fp  # another set of seeds


def test_the_tolerance_curve_is_stamped_with_its_seeds(tmp_path, capsys):
    from experiments.cli.tolerance import main

    out = tmp_path / "tol"
    assert main(["--pos-mm", "0", "--episodes", "2", "--seed", "3", "--out", str(out),
                 "--no-progress"]) == 0
    text = (out / "table.md").read_text()
    assert "| 0 | 2/2 = 1.00 |" in text  # the oracle with no error succeeds
    m = PATTERN.search(text)
    assert m is not None and (int(m[1]), int(m[2]), m[4]) == (3, 4, None)
    assert m[5] == scene_fingerprint(_scenes(3, 4, 5.4))
