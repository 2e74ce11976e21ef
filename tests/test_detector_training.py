"""The detector's data, training and evaluation: labels against independent facts, the
randomisation leaves the environment's look alone, a tiny training run, the metrics on
constructed detections, and the command lines."""

import json
import math
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from regrasp_env import detector as det
from regrasp_env import detector_data as dd
from regrasp_env import detector_eval as ev
from regrasp_env import detector_training as dt
from regrasp_env import render as rd
from regrasp_env.config import ConfigError
from regrasp_env.detector_training import (
    DetectorTrainConfig,
    apply_overrides,
    needle_crop,
    train,
)
from regrasp_env.env import NeedleRegraspEnv

ROOT = pathlib.Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------------------ labels
def _seg(body, link):
    """A segmentation image as PyBullet encodes it: ``body + ((link + 1) << 24)``, -1 empty."""
    seg = np.where(body < 0, -1, body + ((link + 1) << 24))
    return seg.astype(np.int32)


def test_keypoint_visibility_on_a_synthetic_mask():
    H = W = 32
    body = np.full((H, W), -1)
    link = np.zeros((H, W), dtype=int)
    body[10:12, 4:28] = 7  # the needle (body 7): a horizontal wire, links 0..3 of 6 px each
    link[10:12, 4:28] = (np.arange(4, 28) - 4)[None, :] // 6
    boundaries = np.array([0, 2, 4])  # tip end, between links 1 and 2, tail end
    uv = np.array([[4.2, 11.0], [16.0, 11.0], [28.0, 11.0]])
    in_view = np.ones(3, dtype=bool)
    vis = dd.keypoint_visibility(_seg(body, link), uv, in_view, 7, boundaries, n_links=4)
    assert vis.tolist() == [True, True, True]
    covered = body.copy()
    covered[8:14, 13:19] = 3  # a jaw (body 3) over the middle point
    vis = dd.keypoint_visibility(_seg(covered, link), uv, in_view, 7, boundaries, n_links=4)
    assert vis.tolist() == [True, False, True]
    # a point whose neighbourhood shows other links of the needle (it crosses itself there)
    crossed = link.copy()
    crossed[9:13, 14:18] = 0
    vis = dd.keypoint_visibility(_seg(body, crossed), uv, in_view, 7, boundaries, n_links=4)
    assert not vis[1]
    vis = dd.keypoint_visibility(_seg(body, link), uv, np.array([True, False, True]), 7,
                                 boundaries, n_links=4)
    assert not vis[1]  # outside the image or behind the camera


def test_frames_label_the_analytic_projection_and_bare_needles_are_seen():
    renderer = dd.FrameRenderer(dd.SceneVariation(psm1_move_prob=0.0, hide_tools_prob=1.0))
    f = renderer.frame(3)
    env = renderer.env
    uv, in_view = env.sensor.project(env.H_c_n)
    np.testing.assert_array_equal(f.uv[0], uv)
    assert not f.tools[0] and f.visible[0].all() and in_view.all()
    body = rd.decode_segmentation(env.scene.render(env.H_c_n, True)[2][0])[0]
    assert (body == env.scene.sim.bodies["psm1"]).any()  # the tools are back after the render
    renderer.close()


def test_randomised_look_does_not_leak_into_the_default_look():
    a = dd.FrameRenderer()
    first = a.frame(11).images
    randomised = a.frame(11, dd.Appearance()).images
    again = a.frame(11).images
    assert not np.array_equal(first, randomised)
    np.testing.assert_array_equal(first, again)
    a.close()
    # and a scene that was never randomised renders the same
    b = dd.FrameRenderer()
    np.testing.assert_array_equal(b.frame(11).images, first)
    b.close()


def test_pybullet_light_defaults_reproduce_the_default_render():
    from regrasp_env.sim import LIGHTING_DEFAULTS

    env = NeedleRegraspEnv()
    env.reset(seed=2)
    default = env.scene.render(env.H_c_n, False)[0]
    other = env.scene.render(env.H_c_n, False, lighting={"lightAmbientCoeff": 0.2})[0]
    kept = env.scene.render(env.H_c_n, False)[0]  # PyBullet keeps the last light settings
    restored = env.scene.render(env.H_c_n, False, lighting=LIGHTING_DEFAULTS)[0]
    assert not np.array_equal(other, default) and np.array_equal(kept, other)
    np.testing.assert_array_equal(restored, default)
    env.close()


def test_reset_frames_are_the_environments_images():
    plain = dd.SceneVariation(psm1_move_prob=0.0, psm2_near_prob=0.0, psm2_home_shift=0.0,
                              hide_tools_prob=0.0)
    f = dd.render_frames([4], variation=plain)
    env = NeedleRegraspEnv(render_mode="rgb_array")
    env.reset(seed=4)
    img = env.render()
    np.testing.assert_array_equal(np.concatenate(f.images[0], axis=1), img)
    env.close()


def test_photometric_and_background_stay_uint8_and_vary():
    rng = np.random.default_rng(0)
    a = dd.Appearance()
    bg = dd.tissue_background(rng, (64, 80), a, disparity_px=5)
    assert bg.shape == (2, 64, 80, 3) and bg.dtype == np.uint8
    np.testing.assert_array_equal(bg[0][:, :-5], bg[1][:, 5:])  # the right image is shifted
    img = np.full((32, 32, 3), 128, dtype=np.uint8)
    out = dd.photometric(img, rng, a)
    assert out.dtype == np.uint8 and out.shape == img.shape and not np.array_equal(out, img)


# ------------------------------------------------------------------------------ config
def test_configs_validate_and_overrides_name_the_key():
    with pytest.raises(ConfigError, match="crop"):
        DetectorTrainConfig(crop=100)
    with pytest.raises(ConfigError, match="overlap"):
        DetectorTrainConfig(train_seed=0, n_train=500, val_seed=100)
    with pytest.raises(ConfigError, match="blur_sigma"):
        dd.Appearance(blur_sigma=(2.0, 1.0))
    with pytest.raises(ConfigError, match="thresholds.*at least 1"):   # max() of none, later
        DetectorTrainConfig(thresholds=[])
    cfg = apply_overrides(DetectorTrainConfig(), ["net.threshold=0.3", "epochs=2",
                                                  "appearance.blur_prob=0"])
    assert cfg.net.threshold == 0.3 and cfg.epochs == 2 and cfg.appearance.blur_prob == 0.0
    with pytest.raises(ConfigError, match="unknown key 'nope'"):
        apply_overrides(cfg, ["net.nope=1"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        apply_overrides(cfg, ["epochs"])
    with pytest.raises(ConfigError, match="threshold"):
        apply_overrides(cfg, ["net.threshold=2"])


def test_committed_training_yaml_equals_the_defaults():
    path = ROOT / "configs" / "detector" / "train.yaml"
    assert DetectorTrainConfig.from_yaml(path) == DetectorTrainConfig()


def test_needle_crops_are_aligned_and_hold_the_needle():
    rng = np.random.default_rng(0)
    for _ in range(200):
        uv = rng.uniform(0.0, 256.0, (5, 2))
        vis = rng.random(5) < 0.8
        x0, y0 = needle_crop(uv, vis, (256, 256), 160, rng, random_prob=0.0)
        assert x0 % 16 == 0 and y0 % 16 == 0 and 0 <= x0 <= 96 and 0 <= y0 <= 96
        if vis.any():
            c = uv[vis].mean(axis=0)
            assert x0 <= c[0] < x0 + 160 and y0 <= c[1] < y0 + 160


# ------------------------------------------------------------------------------ metrics
def _frames(uv, visible):
    n = len(uv)
    return dd.Frames(np.zeros((n, 2, 16, 16, 3), np.uint8), uv, visible, visible,
                     np.arange(n), np.ones(n, bool))


def test_metrics_on_constructed_detections():
    truth = np.zeros((1, 2, 5, 2))
    truth[..., 0] = np.arange(5) * 20.0 + 10.0  # keypoints along a row, tail at u = 10
    truth[..., 1] = 50.0
    seen = np.ones((1, 2, 5), bool)
    seen[0, 1, 2] = False  # hidden in the right image
    found = truth.copy()
    found[0, 0, 1, 0] += 1.0       # 1 px off
    found[0, 0, 2, 1] += 8.0       # 8 px off (wild)
    found[0, 0, 0] = truth[0, 0, 4]  # the tail detected on the tip
    vis = np.ones((1, 2, 5), bool)
    vis[0, 1, 3] = False           # a miss
    d = ev.Detections(np.where(vis[..., None], found, np.nan), vis, vis.astype(float), found)
    m = ev.accuracy(d, _frames(truth, seen))
    assert m["detected"] == 9 and m["seen"] == 9
    errs = np.sort([0, 1, 8, 80, 0, 0, 0, 0, 0])
    assert m["median_px"] == pytest.approx(np.median(errs))
    assert m["p95_px"] == pytest.approx(np.percentile(errs, 95))
    assert m["frac_over_5px"] == pytest.approx(2 / 9)
    assert m["swap_rate"] == pytest.approx(1 / 4)    # 4 detected ends, 1 on the other end
    assert m["miss_rate"] == pytest.approx(1 / 9)
    assert m["false_rate"] == pytest.approx(1 / 9)   # the hidden middle point was reported
    assert m["good_rate"] == pytest.approx(6 / 9)
    table = ev.markdown_table({"constructed": m})
    assert table.splitlines()[2].startswith("| constructed | 1 | 9 | 0.00 |")
    assert "n/a" in ev.markdown_table({"empty": {"frames": 0, "detected": 0,
                                                 "median_px": math.nan}})


# ------------------------------------------------------------------------------ training
@pytest.mark.slow
def test_tiny_training_run_writes_a_loadable_checkpoint(tmp_path):
    cfg = DetectorTrainConfig(n_train=6, n_val=3, epochs=1, batch_size=4, crop=64,
                              net=det.DetectorConfig(channels=(8, 8, 8, 8)))
    meta = train(cfg, tmp_path, command="pytest", progress=False)
    for name in ("model.pt", "config.yaml", "meta.json", "log.csv", "curve.png",
                 "examples.png"):
        assert (tmp_path / name).is_file(), name
    assert meta["command"] == "pytest" and "torch" in meta["versions"]
    assert _strict_json(tmp_path / "meta.json")["best_epoch"] == 1
    d = det.load_detector(tmp_path)
    assert d.threshold == meta["threshold"] and d.config.channels == (8, 8, 8, 8)
    assert DetectorTrainConfig.from_yaml(tmp_path / "config.yaml") == cfg
    uv, vis, conf = d.detect(np.zeros((2, 256, 256, 3), np.uint8))
    assert uv.shape == (2, 5, 2) and vis.shape == conf.shape == (2, 5)


def _strict_json(path):
    """The file as JSON, refusing ``NaN`` and ``Infinity`` (not JSON; strict readers fail)."""

    def refuse(name):
        raise ValueError(f"{path}: {name} is not JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_json_ready_writes_undefined_metrics_as_null():
    from regrasp_env.config import json_ready

    meta = {"median_px": math.nan, "p95": np.float64(np.inf), "rates": [1.0, -math.inf],
            "nested": {"n": np.int64(3), "a": np.array([0.5, np.nan])}, "name": "x"}
    text = json.dumps(json_ready(meta))
    assert json.loads(text, parse_constant=lambda c: pytest.fail(c)) == {
        "median_px": None, "p95": None, "rates": [1.0, None],
        "nested": {"n": 3, "a": [0.5, None]}, "name": "x"}
    assert meta["median_px"] != meta["median_px"]      # the original is left as it was


def _tiny(epochs):
    return DetectorTrainConfig(n_train=6, n_val=3, epochs=epochs, batch_size=4, crop=64,
                               net=det.DetectorConfig(channels=(8, 8, 8, 8)))


def _interrupt_at(monkeypatch, call):
    """Make the ``call``-th loss evaluation raise KeyboardInterrupt (the tiny config has 3
    batches per epoch: call 4 is epoch 2's first)."""
    calls = []
    loss = dt.heatmap_loss

    def interrupting(*args, **kwargs):
        calls.append(1)
        if len(calls) == call:
            raise KeyboardInterrupt
        return loss(*args, **kwargs)

    monkeypatch.setattr(dt, "heatmap_loss", interrupting)


@pytest.mark.slow
def test_interrupted_training_finishes_with_the_best_epoch_and_replaces_the_earlier_run(
        tmp_path, monkeypatch):
    earlier = {"model.pt": b"earlier", "meta.json": b"{}", "examples.png": b"earlier"}
    for name, data in earlier.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "notes.txt").write_text("the user's")
    with pytest.raises(FileExistsError, match="model.pt"):
        train(_tiny(2), tmp_path, progress=False)
    assert (tmp_path / "model.pt").read_bytes() == b"earlier"
    _interrupt_at(monkeypatch, 4)
    meta = train(_tiny(2), tmp_path, progress=False, overwrite=True)
    assert meta["interrupted"] == {"epoch": 2, "epochs_done": 1} and meta["best_epoch"] == 1
    assert sorted(meta["replaced"]) == sorted(earlier)
    assert json.loads((tmp_path / "meta.json").read_text())["interrupted"]["epoch"] == 2
    assert (tmp_path / "examples.png").read_bytes() != b"earlier"
    assert (tmp_path / "notes.txt").read_text() == "the user's"
    assert len((tmp_path / "log.csv").read_text().splitlines()) == 2    # header, epoch 1
    assert det.load_detector(tmp_path).threshold == meta["threshold"]


@pytest.mark.slow
def test_interrupted_first_epoch_saves_nothing(tmp_path, monkeypatch):
    _interrupt_at(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        train(_tiny(2), tmp_path / "run", progress=False)
    assert list((tmp_path / "run").iterdir()) == []


def test_the_script_reports_an_interruption_before_the_first_epoch(tmp_path, monkeypatch,
                                                                   capsys):
    from experiments.cli.train_detector import main

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(dt, "train", interrupted)
    assert main(["--out", str(tmp_path / "run"), "--no-progress"]) == 130
    assert capsys.readouterr().err.strip().splitlines() == [
        "interrupted before the first epoch ended: nothing saved"]


# ------------------------------------------------------------------------------ scripts
def _run(*args, check=True):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT,
                          check=check, timeout=300)


@pytest.mark.parametrize("name", ["train_detector", "eval_detector"])
def test_detector_scripts_are_thin_and_have_help(name):
    path = ROOT / "scripts" / f"{name}.py"
    assert len(path.read_text().splitlines()) <= 250
    assert _run(str(path), "--help").stdout.startswith("usage:")


def test_bad_input_is_one_line(tmp_path):
    out = _run("scripts/train_detector.py", "--set", "net.nope=1", "--out",
               str(tmp_path / "r"), check=False)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
    assert "nope" in out.stderr and not (tmp_path / "r").exists()
    (tmp_path / "earlier").mkdir()
    (tmp_path / "earlier" / "model.pt").write_bytes(b"earlier")
    out = _run("scripts/train_detector.py", "--out", str(tmp_path / "earlier"), check=False)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
    assert "model.pt" in out.stderr and "--overwrite" in out.stderr
    assert (tmp_path / "earlier" / "model.pt").read_bytes() == b"earlier"
    out = _run("scripts/eval_detector.py", "--checkpoint", str(tmp_path / "missing.pt"),
               check=False)
    assert out.returncode == 2 and out.stderr.strip().splitlines() == [
        f"error: detector checkpoint not found: {tmp_path / 'missing.pt'}"]


@pytest.mark.parametrize("name", ["train_detector", "eval_detector"])
def test_an_out_under_a_file_is_refused_in_one_line_before_any_work(tmp_path, monkeypatch, capsys,
                                                                    name):
    """Both detector command lines check ``--out`` as the other command lines do
    (:func:`experiments.store.check_writable`): a file in its path is one line, exit code 2,
    before any frame is rendered."""
    import importlib

    from regrasp_env import detector_data as dd

    monkeypatch.setattr(dd, "render_frames", lambda *a, **k: pytest.fail("frames rendered"))
    monkeypatch.setattr(dt, "train", lambda *a, **k: pytest.fail("training started"))
    blocker = tmp_path / "notes.txt"
    blocker.write_text("the user's")
    out = blocker / "run"
    main = importlib.import_module(f"experiments.cli.{name}").main
    assert main(["--out", str(out), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"error: output directory {out}: {blocker} exists and is not a directory"]
    assert blocker.read_text() == "the user's"
