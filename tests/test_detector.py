"""The keypoint detector: pre- and post-processing against known heatmaps, checkpoints and their
errors."""

import math

import numpy as np
import pytest
import torch

from regrasp_env import detector as det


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
