"""The keypoint detector: pre- and post-processing against known heatmaps, checkpoints and their
errors."""

import math

import numpy as np
import pytest
import torch

from regrasp_env import detector as det
from regrasp_env import geometry as geo


def _blob(u, v, shape=(64, 64), stride=4, sigma_px=4.0):
    """A Gaussian blob centred at image point (u, v), sampled at the centres of heatmap cells
    (cell (r, c) is the image point (stride (c + 1/2), stride (r + 1/2)))."""
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    x, y = stride * (cols + 0.5), stride * (rows + 0.5)
    return np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2.0 * sigma_px**2))


# ------------------------------------------------------------------ pre- and post-processing
def test_decoding_finds_a_gaussian_blob_to_sub_pixel_accuracy():
    rng = np.random.default_rng(0)
    centres = rng.uniform(8.0, 248.0, (40, 2))
    maps = np.stack([_blob(u, v) for u, v in centres])
    uv, conf = det.decode_heatmaps(maps, sigma=1.0)
    assert np.abs(uv - centres).max() < 0.05  # px; the arg-max cell alone is off by up to 2 px
    cell = det.STRIDE * (np.floor(centres / det.STRIDE) + 0.5)
    assert np.abs(cell - centres).max() > 1.5
    # the confidence is the map's maximum: the blob's value at the nearest cell centre
    d2 = ((cell - centres) ** 2).sum(axis=-1)
    np.testing.assert_allclose(conf, np.exp(-d2 / 32.0), rtol=1e-5)


def test_decoding_without_smoothing_and_scaled_blobs():
    uv, conf = det.decode_heatmaps(0.3 * _blob(101.3, 57.9)[None], sigma=0.0)
    np.testing.assert_allclose(uv[0], [101.3, 57.9], atol=0.02)
    assert conf[0] == pytest.approx(0.3 * math.exp(-((102 - 101.3) ** 2 + (58 - 57.9) ** 2)
                                                   / 32.0), rel=1e-5)


def test_decoding_at_the_border_and_of_empty_maps_is_finite():
    uv, conf = det.decode_heatmaps(np.stack([_blob(1.0, 130.0), np.zeros((64, 64))]), 1.0)
    assert np.all(np.isfinite(uv)) and conf[1] == 0.0
    assert abs(uv[0, 1] - 130.0) < 0.05 and abs(uv[0, 0] - 1.0) < det.STRIDE


def test_heatmap_targets_are_gaussians_at_the_keypoints():
    uv = np.array([[37.2, 90.7], [200.0, 5.5], [10.0, 10.0]])
    vis = np.array([True, True, False])
    t = det.heatmap_targets(uv, vis, (64, 64), sigma=1.0)
    assert t.shape == (3, 64, 64) and t.dtype == np.float32
    np.testing.assert_allclose(t[0], _blob(37.2, 90.7), atol=1e-6)
    np.testing.assert_allclose(t[1], _blob(200.0, 5.5), atol=1e-6)
    assert not t[2].any()  # a hidden point: "not there"
    # the peak sits in the cell that contains the point
    r, c = np.unravel_index(np.argmax(t[0]), t[0].shape)
    assert (c, r) == (int(37.2 // 4), int(90.7 // 4))


def test_input_normalisation_and_bad_images():
    img = np.zeros((2, 32, 48, 3), dtype=np.uint8)
    img[0, 0, 0] = (0, 128, 255)
    x = det.to_tensor(img)
    assert x.shape == (2, 3, 32, 48) and x.dtype == torch.float32
    np.testing.assert_allclose(x[0, :, 0, 0].numpy(), [-2.0, 128 / 63.75 - 2.0, 2.0], atol=1e-6)
    with pytest.raises(ValueError, match="uint8"):
        det.to_tensor(img.astype(np.float32))
    with pytest.raises(ValueError, match="multiples of 16"):
        det.to_tensor(np.zeros((1, 30, 32, 3), dtype=np.uint8))


def test_detect_flags_low_confidence_points_and_checks_stereo_rows(monkeypatch):
    cfg = det.DetectorConfig(threshold=0.5, stereo_check_px=3.0)
    d = det.Detector(det.HeatmapNet(cfg), cfg)
    maps = np.zeros((2, 5, 64, 64))
    maps[0, 0], maps[1, 0] = _blob(50.0, 60.0), _blob(40.0, 60.5)   # a stereo match
    maps[0, 1], maps[1, 1] = _blob(80.0, 60.0), _blob(70.0, 90.0)   # rows disagree
    maps[0, 2] = 0.4 * _blob(100.0, 100.0)                          # under the threshold
    monkeypatch.setattr(d, "heatmaps", lambda images: maps)
    uv, vis, conf = d.detect(np.zeros((2, 256, 256, 3), dtype=np.uint8))
    assert vis[:, 0].all() and not vis[:, 1].any() and not vis[:, 2:].any()
    np.testing.assert_allclose(uv[:, 0], [[50.0, 60.0], [40.0, 60.5]], atol=0.05)
    assert np.isnan(uv[~vis]).all()
    assert conf[0, 2] == pytest.approx(0.4 * math.exp(-8.0 / 32.0), rel=1e-5)  # nearest cell


def _arc(c, A, B, n=5):
    """The keypoints of an affine image ``c + A cos g + B sin g`` of the needle's circle."""
    g = geo.keypoint_angles(n)
    return c + np.cos(g)[:, None] * np.asarray(A) + np.sin(g)[:, None] * np.asarray(B)


def test_arc_fit_keeps_exact_keypoints_and_the_ends():
    rng = np.random.default_rng(3)
    uv = np.stack([_arc(rng.uniform(60, 200, 2), rng.normal(0, 20, 2), rng.normal(0, 20, 2))
                   for _ in range(20)])
    conf = rng.uniform(0.3, 1.0, (20, 5))
    out = det.refine_on_arc(uv, conf)
    np.testing.assert_allclose(out, uv, atol=1e-4)
    shifted = uv + rng.normal(0, 3.0, uv.shape)
    out = det.refine_on_arc(shifted, conf)
    np.testing.assert_array_equal(out[:, [0, -1]], shifted[:, [0, -1]])  # ends as detected


def test_arc_fit_pins_body_points_slid_along_the_wire():
    # body points slid along the arc by up to +-5 px (nothing marks them there), ends exact:
    # the fit reads them off the arc the ends and their across-wire positions fix
    rng = np.random.default_rng(4)
    g = geo.keypoint_angles(5)
    before, after = [], []
    for _ in range(50):
        c, A, B = rng.uniform(60, 200, 2), rng.normal(0, 20, 2), rng.normal(0, 20, 2)
        if min(np.linalg.svd(np.stack([A, B]))[1]) < 8.0:  # a needle seen nearly edge-on
            continue
        truth = _arc(c, A, B)
        tangent = -np.sin(g)[:, None] * A + np.cos(g)[:, None] * B
        speed = np.linalg.norm(tangent, axis=1)
        slide = rng.uniform(-5.0, 5.0, 5) / speed  # angle offsets that move ~5 px at most
        slid = c + np.cos(g + slide)[:, None] * A + np.sin(g + slide)[:, None] * B
        slid[[0, -1]] = truth[[0, -1]]
        out = det.refine_on_arc(slid, np.ones(5))
        before.append(np.linalg.norm(slid - truth, axis=1)[1:-1])
        after.append(np.linalg.norm(out - truth, axis=1)[1:-1])
    assert len(before) > 20
    assert np.mean(after) < 0.4 * np.mean(before)


def test_arc_fit_along_std_matches_the_spread_of_fits_to_noisy_points():
    # the predicted standard error along the wire is the linear propagation of the fit's error
    # scales: fitting many draws of points perturbed with exactly those scales (ends
    # isotropic, body points along / across the true arc) must spread the fitted body points
    # along the arc by that much
    rng = np.random.default_rng(11)
    g = geo.keypoint_angles(5)
    c, A, B = np.array([128.0, 120.0]), np.array([24.0, 6.0]), np.array([-5.0, 18.0])
    truth = _arc(c, A, B)
    t = -np.sin(g)[:, None] * A + np.cos(g)[:, None] * B
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    draws = 4000
    along_s = np.where(np.arange(5) % 4 == 0, det.ARC_SIGMA_END_PX, det.ARC_SIGMA_ALONG_PX)
    across_s = np.where(np.arange(5) % 4 == 0, det.ARC_SIGMA_END_PX, det.ARC_SIGMA_ACROSS_PX)
    noisy = (truth + rng.normal(0, 1, (draws, 5, 1)) * along_s[:, None] * t
             + rng.normal(0, 1, (draws, 5, 1)) * across_s[:, None] * n)
    out, along = det.refine_on_arc_std(noisy, np.ones((draws, 5)))
    spread = np.std(np.einsum("nkd,kd->nk", out - truth, t), axis=0)
    np.testing.assert_allclose(np.median(along, axis=0)[1:-1], spread[1:-1], rtol=0.15)
    np.testing.assert_array_equal(along[:, [0, -1]], 0.0)  # the ends are not fitted


def test_arc_fit_along_std_grows_when_an_end_is_missing_and_detect_withholds_those():
    uv = _arc(np.array([128.0, 128.0]), [20.0, 0.0], [0.0, 25.0])
    both = det.refine_on_arc_std(uv, np.ones(5))[1]
    weak = det.refine_on_arc_std(uv, np.array([0.05, 1.0, 1.0, 1.0, 1.0]))[1]  # tail left out
    assert np.all(both[1:-1] < 1.2)
    # the body points' positions along the wire now rest on their own loose placement and the
    # tip alone; the nearest the hidden tail is placed worst
    assert np.all(weak[1:-1] > both[1:-1])
    assert weak[1] > 1.5 > max(both)
    d = det.Detector(det.HeatmapNet(det.DetectorConfig()), det.DetectorConfig())
    assert d.placed(weak).tolist() == [True, False] + (weak[2:] <= 1.5).tolist()
    assert d.replace(max_along_std_px=None).placed(weak).all()
    assert d.placed(np.full(5, np.nan)).all()  # no fit: the detections stay


def test_arc_fit_needs_three_confident_points_and_tolerates_undetected_ones():
    uv = _arc(np.array([128.0, 128.0]), [20.0, 0.0], [0.0, 25.0]) + [[0, 0], [2, 2], [3, -1],
                                                                      [0, 4], [0, 0]]
    conf = np.array([0.9, 0.9, 0.1, 0.1, 0.1])  # two points with enough confidence
    np.testing.assert_array_equal(det.refine_on_arc(uv, conf, min_confidence=0.2), uv)
    nan = uv.copy()
    nan[2] = np.nan  # an undetected point: left out of the fit, and stays NaN
    out = det.refine_on_arc(nan, np.array([0.9, 0.9, 0.9, 0.9, 0.9]))
    assert np.isfinite(out[[0, 1, 3, 4]]).all()
    assert out.shape == uv.shape


# ------------------------------------------------------------------------------ checkpoints
def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    cfg = det.DetectorConfig(channels=(8, 8, 8, 8), threshold=0.3)
    net = det.HeatmapNet(cfg)
    for p in net.parameters():  # not the initial values
        p.data.normal_(0.0, 0.1)
    file = det.save_checkpoint(tmp_path, net, cfg)
    assert file == tmp_path / "model.pt"
    d = det.load_detector(tmp_path)
    assert d.config == cfg and d.threshold == 0.3 and d.source == str(file)
    img = np.random.default_rng(1).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    with torch.inference_mode():
        ref = torch.sigmoid(net.eval()(det.to_tensor(img))).numpy()
    np.testing.assert_allclose(d.heatmaps(img), ref, atol=1e-6)
    assert det.load_detector(file, threshold=0.7).threshold == 0.7


def test_missing_and_corrupt_checkpoints_are_one_clear_error(tmp_path):
    missing = tmp_path / "nope.pt"
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        det.load_detector(missing)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(ValueError, match="corrupt.pt: not a readable detector checkpoint"):
        det.load_detector(corrupt)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match="foreign.pt: not a needle-regrasp"):
        det.load_detector(foreign)
    cfg = det.DetectorConfig(channels=(8, 8, 8, 8))
    mismatch = det.save_checkpoint(tmp_path / "mismatch.pt", det.HeatmapNet(cfg), cfg)
    data = torch.load(mismatch, weights_only=True)
    data["config"]["channels"] = [16, 16, 16, 16]
    torch.save(data, mismatch)
    with pytest.raises(ValueError, match="mismatch.pt: weights do not fit"):
        det.load_detector(mismatch)
    for err in (FileNotFoundError, ValueError):
        try:
            det.load_detector(missing if err is FileNotFoundError else corrupt)
        except err as exc:
            assert len(str(exc).splitlines()) == 1


def test_arc_fit_of_stereo_pairs_uses_shared_rows_and_the_disparity():
    # a needle at depth Z seen by the environment's rig: the right image is the left one shifted
    # by the disparity f b / Z; a jaw hides the tip in both, the body points slide along the wire
    from regrasp_env.camera import StereoCamera
    from regrasp_env.geometry import DEFAULT_NEEDLE_RADIUS

    cam = StereoCamera()
    assert det.ENV_RADIUS_OVER_BASELINE == pytest.approx(DEFAULT_NEEDLE_RADIUS / cam.baseline)
    rng = np.random.default_rng(5)
    g = geo.keypoint_angles(5)
    errs = {"mono": [], "pairs": [], "pairs+size": [], "raw": []}
    for _ in range(40):
        z = rng.uniform(0.08, 0.12)
        a = cam.focal_px * DEFAULT_NEEDLE_RADIUS / z  # the circle's image radius
        rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        A, B = a * rot[:2, 0], a * rot[:2, 1]
        c = rng.uniform(90, 160, 2)
        left = _arc(c, A, B)
        disparity = cam.focal_px * cam.baseline / z
        right = left - [disparity, 0.0]
        truth = np.stack([left, right])
        tangent = -np.sin(g)[:, None] * A + np.cos(g)[:, None] * B
        # the same slide in both images (the two views look alike), and a little apiece
        slide = (rng.uniform(-4.0, 4.0, 5) + rng.uniform(-0.5, 0.5, (2, 5))
                 ) / np.linalg.norm(tangent, axis=1)
        seen = truth.copy()
        for cam_i, off in ((0, [0.0, 0.0]), (1, [-disparity, 0.0])):
            gg = g + slide[cam_i]
            seen[cam_i] = (c + off + np.cos(gg)[:, None] * A + np.sin(gg)[:, None] * B)
        seen[:, 0] = truth[:, 0]
        conf = np.ones((2, 5))
        conf[:, -1] = 0.0  # the tip hidden in both images
        seen[:, -1] = np.nan
        err = {"raw": seen,
               "mono": det.refine_on_arc(seen, conf),
               "pairs": det.refine_on_arc(seen, conf, pairs=True),
               "pairs+size": det.refine_on_arc(seen, conf, pairs=True,
                                               radius_over_baseline=DEFAULT_NEEDLE_RADIUS
                                               / cam.baseline)}
        for k, v in err.items():
            errs[k].append(np.linalg.norm(v[:, 1:4] - truth[:, 1:4], axis=-1))
    mean = {k: float(np.mean(v)) for k, v in errs.items()}
    # one end and the wire leave the arc's size free: only the disparity pins the body points
    assert mean["pairs+size"] < 0.5 * mean["raw"]
    assert mean["pairs+size"] < 0.75 * min(mean["mono"], mean["pairs"])
    assert mean["mono"] < mean["raw"]


def test_the_sensor_gives_the_detector_its_rig():
    cfg = det.DetectorConfig()
    d = det.Detector(det.HeatmapNet(cfg), cfg)
    assert d.for_rig(5.4e-3, 5e-3) is d
    assert d.for_rig(2.7e-3, 5e-3).config.arc_radius_over_baseline == pytest.approx(0.54)
    free = d.replace(arc_radius_over_baseline=None)
    assert free.for_rig(2.7e-3, 5e-3) is free
