"""Training of the keypoint detector (:mod:`regrasp_env.detector`); ``scripts/train_detector.py``
is its command line.

Recipe (:func:`train`, every number a field of :class:`DetectorTrainConfig`)
--------------------------------------------------------------------------
1. **Data**: ``n_train`` frames from the reset seeds ``train_seed + i`` and ``n_val`` from
   ``val_seed + i`` (disjoint ranges; the evaluation of :mod:`regrasp_env.detector_eval` uses a
   third), rendered by :class:`regrasp_env.detector_data.FrameRenderer` with the arms moved as in
   an episode. A training frame has the domain-randomised look with probability
   ``randomize_prob`` and the environment's look otherwise; validation frames have the
   environment's look (what ``keypoints="detector"`` sees). Both images of a pair are used.
2. **Batches**: ``crop`` x ``crop`` windows (at offsets that are multiples of the net's total
   stride, so a crop's heatmap cells are the full image's) that contain the needle's centre,
   or, with probability ``random_crop_prob``, anywhere; then :func:`regrasp_env.detector_data.
   photometric` (gain, gamma, blur, noise) with probability ``photometric_prob``. No flips: a
   mirror image swaps the arc's sense, which is what tells the tip from the tail.
3. **Loss**: :func:`heatmap_loss` (a focal cross-entropy) of the heatmaps against the Gaussian
   targets :func:`regrasp_env.detector.heatmap_targets` (all-zero maps for points that are
   hidden or outside the crop), AdamW with a cosine learning-rate decay, single-threaded
   (``torch_threads``).
4. **Selection**: after each epoch the validation frames are detected; the epoch with the best
   :func:`regrasp_env.detector_eval.score` (per seen point, the points found within 3 px less
   twice the detections off by more than 5 px) is kept; then the confidence threshold is
   chosen on the validation frames by the same score.

Outputs in the run directory: ``model.pt`` (:func:`regrasp_env.detector.save_checkpoint`),
``config.yaml`` (this config), ``meta.json`` (command, seeds, library versions, timings, dataset
and validation figures), ``log.csv`` (one row per epoch), ``curve.png`` and ``examples.png``
(validation detections, good and bad). A directory that holds an earlier run's outputs (any of
:data:`OUTPUTS`) is refused unless ``overwrite`` is given; then they are deleted once the frames
are rendered, before this run writes, so no file of the earlier run passes as this run's.

Interruption (Ctrl-C, ``KeyboardInterrupt``): while rendering, nothing is written (an earlier
run's files stay) and the interruption propagates; during training, after at least one epoch,
the run stops and finishes with the best epoch so far (threshold, checkpoint, records, with
``meta["interrupted"]`` naming the epoch it stopped in); before the first epoch has ended,
``log.csv`` is removed and the interruption propagates.
"""

from __future__ import annotations

import csv
import json
import math
import os
import pathlib
import platform
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from regrasp_env import detector as det
from regrasp_env import detector_eval as ev
from regrasp_env.config import (
    Check,
    Config,
    ConfigError,
    integer,
    json_ready,
    nonneg,
    param,
    parse_yaml,
    positive,
    sequence,
    unit_interval,
)
from regrasp_env.detector_data import Appearance, Frames, SceneVariation, photometric

OUTPUTS = ("model.pt", "config.yaml", "meta.json", "log.csv", "curve.png", "examples.png")
"""The files a training run writes into its directory."""

LOG_FIELDS = ("epoch", "wall_s", "loss", "val_median_px", "val_p95_px", "val_frac_over_5px",
              "val_miss_rate", "val_swap_rate", "val_score", "lr")


def _sub(cls: type[Config]) -> Check:
    """A nested config: an instance of ``cls`` or a mapping of its fields."""

    def check(where: str, value: Any) -> Config:
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            return cls.from_dict(value, source=where)
        raise ConfigError(f"{where} must be a mapping of {cls.__name__} keys, got {value!r}")

    return check


@dataclass(frozen=True, kw_only=True)
class DetectorTrainConfig(Config):
    """Everything :func:`train` does (see the module docstring)."""

    n_train: int = param(4000, integer(min=1), "training frames (stereo pairs)")
    n_val: int = param(200, integer(min=1), "validation frames")
    train_seed: int = param(100_000, integer(min=0), "first reset seed of the training frames")
    val_seed: int = param(200_000, integer(min=0), "first reset seed of the validation frames")
    seed: int = param(0, integer(min=0), "seed of the weights, batches and augmentation")
    epochs: int = param(20, integer(min=1), "passes over the training images")
    batch_size: int = param(16, integer(min=1), "images per batch")
    crop: int = param(128, integer(min=det.INPUT_MULTIPLE),
                      "training crop side (px; a multiple of 16)")
    random_crop_prob: float = param(0.15, unit_interval, "probability of a crop anywhere "
                                                         "(rather than around the needle)")
    randomize_prob: float = param(0.75, unit_interval, "share of training frames rendered with "
                                                       "the randomised look")
    photometric_prob: float = param(0.75, unit_interval, "probability of gain/gamma/blur/noise "
                                                         "per training image")
    learning_rate: float = param(3e-3, positive, "AdamW initial learning rate")
    weight_decay: float = param(1e-4, nonneg, "AdamW weight decay")
    focal_beta: float = param(2.0, nonneg, "focusing exponent of the quality focal loss")
    torch_threads: int = param(1, integer(min=1), "torch threads while training")
    thresholds: tuple[float, ...] = param(
        (0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.7),
        sequence(unit_interval, min_length=1),
        "confidence thresholds tried on the validation frames")
    net: det.DetectorConfig = param(det.DetectorConfig(), _sub(det.DetectorConfig),
                                    "the network and its decoding")
    scenes: SceneVariation = param(SceneVariation(), _sub(SceneVariation),
                                   "how the arms are moved from the reset scenes")
    appearance: Appearance = param(Appearance(), _sub(Appearance), "the domain randomisation")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.crop % det.INPUT_MULTIPLE:
            raise ConfigError(f"DetectorTrainConfig.crop ('crop') must be a multiple of "
                              f"{det.INPUT_MULTIPLE}, got {self.crop}")
        lo, hi = sorted((self.train_seed, self.val_seed))
        n_lo = self.n_train if lo == self.train_seed else self.n_val
        if lo + n_lo > hi:
            raise ConfigError("the training and validation seed ranges overlap "
                              f"(train {self.train_seed}+{self.n_train}, "
                              f"val {self.val_seed}+{self.n_val})")


def apply_overrides(cfg: DetectorTrainConfig, items: list[str] | tuple[str, ...]
                    ) -> DetectorTrainConfig:
    """``cfg`` with ``KEY=VALUE`` overrides (the value read as YAML; nested keys with dots,
    e.g. ``net.threshold=0.4``); unknown keys and bad values are a ``ConfigError`` naming them.
    """
    data = cfg.to_dict()
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE")
        node = data
        parts = key.split(".")
        for depth, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                where = ".".join(parts[:depth]) or "the config"
                valid = sorted(node) if isinstance(node, dict) else []
                raise ConfigError(f"--set {key}: unknown key {part!r} in {where}; "
                                  f"valid keys: {valid}")
            if depth < len(parts) - 1:
                node = node[part]
        node[parts[-1]] = parse_yaml(text, source=f"--set {key}")
    return DetectorTrainConfig.from_dict(data, source="--set")


# ------------------------------------------------------------------------------ batches
def needle_crop(uv: np.ndarray, visible: np.ndarray, image_shape: tuple[int, int], crop: int,
                rng: np.random.Generator, random_prob: float) -> tuple[int, int]:
    """Top-left ``(x0, y0)`` of a training crop (multiples of :data:`detector.INPUT_MULTIPLE`):
    one that contains the needle's centre (the mean of the visible keypoints), or, with
    probability ``random_prob`` or when no point is visible, anywhere."""
    H, W = image_shape
    m = det.INPUT_MULTIPLE
    nx, ny = (W - crop) // m, (H - crop) // m
    pts = uv[visible]
    if len(pts) == 0 or rng.random() < random_prob:
        return m * int(rng.integers(0, nx + 1)), m * int(rng.integers(0, ny + 1))
    cx, cy = pts.mean(axis=0)
    margin = 0.15 * crop

    def start(c: float, n: int) -> int:
        lo = max(0, math.ceil((c + margin - crop) / m))
        hi = min(n, math.floor((c - margin) / m))
        return m * int(rng.integers(lo, hi + 1)) if hi >= lo else m * min(max(round(
            (c - crop / 2) / m), 0), n)

    return start(cx, nx), start(cy, ny)


def make_batch(frames: Frames, index: np.ndarray, cfg: DetectorTrainConfig,
               rng: np.random.Generator, randomized: np.ndarray
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Inputs ``(B, 3, crop, crop)`` and heatmap targets ``(B, K, crop/4, crop/4)`` of the
    images ``index`` (flat indices ``frame * 2 + camera``)."""
    crop = cfg.crop
    hm = crop // det.STRIDE
    imgs = np.empty((len(index), crop, crop, 3), dtype=np.uint8)
    uvs = np.empty((len(index), det.N_KEYPOINTS, 2))
    vis = np.empty((len(index), det.N_KEYPOINTS), dtype=bool)
    H, W = frames.images.shape[2:4]
    for b, flat in enumerate(index):
        f, cam = divmod(int(flat), 2)
        uv, v = frames.uv[f, cam], frames.visible[f, cam]
        x0, y0 = needle_crop(uv, v, (H, W), crop, rng, cfg.random_crop_prob)
        img = frames.images[f, cam, y0:y0 + crop, x0:x0 + crop]
        if randomized[f] and rng.random() < cfg.photometric_prob:
            img = photometric(img, rng, cfg.appearance)
        imgs[b] = img
        uvs[b] = uv - [x0, y0]
        inside = np.all((uvs[b] >= 0.0) & (uvs[b] < crop), axis=-1)
        vis[b] = v & inside
    x = det.to_tensor(imgs)
    t = torch.from_numpy(det.heatmap_targets(uvs, vis, (hm, hm), cfg.net.sigma))
    return x, t


def heatmap_loss(logits: torch.Tensor, target: torch.Tensor, beta: float) -> torch.Tensor:
    """The quality focal loss of Li et al. (2020, "Generalized Focal Loss"), a focal binary
    cross-entropy for soft targets: ``sum |t - p|^beta BCE(p, t)`` with ``p = sigmoid(logits)``,
    per keypoint present in the batch (its minimum is ``p = t``, so the heatmaps stay Gaussian
    for the sub-pixel decoding; the focus keeps the many empty cells from drowning the few at
    the keypoints)."""
    p = torch.sigmoid(logits)
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    n = (target.amax(dim=(-1, -2)) > 0.5).sum().clamp(min=1)
    return ((target - p).abs().pow(beta) * bce).sum() / n


# ------------------------------------------------------------------------------ records
def library_versions() -> dict[str, str]:
    """Versions of what a detector checkpoint depends on (for ``meta.json``)."""
    import cv2
    import pybullet  # noqa: F401

    out = {"python": platform.python_version(), "platform": platform.platform(),
           "numpy": np.__version__, "torch": torch.__version__, "opencv": cv2.__version__}
    try:
        from importlib.metadata import version

        out["pybullet"] = version("pybullet")
    except Exception:  # pragma: no cover (not installed as a distribution)
        pass
    return out


def _plot_curve(rows: list[dict[str, Any]], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in rows]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
    a1.semilogy(ep, [r["loss"] for r in rows], "o-")
    a1.set_xlabel("epoch")
    a1.set_ylabel("training loss")
    for key, label in (("val_median_px", "median px"), ("val_p95_px", "95th pct px")):
        a2.plot(ep, [r[key] for r in rows], "o-", label=label)
    a2.set_xlabel("epoch")
    a2.set_ylabel("validation error (px)")
    a3 = a2.twinx()
    a3.plot(ep, [r["val_miss_rate"] for r in rows], "s--", color="0.5", label="miss rate")
    a3.set_ylabel("miss rate")
    a2.legend(loc="upper right", fontsize=8)
    a2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# ------------------------------------------------------------------------------ training
Say = Callable[[str], None]


def _bar(total: int, desc: str, unit: str, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not progress, dynamic_ncols=True)


def earlier_outputs(out: str | os.PathLike) -> list[str]:
    """The names of :data:`OUTPUTS` that exist in ``out``."""
    return [name for name in OUTPUTS if (pathlib.Path(out) / name).exists()]


def train(cfg: DetectorTrainConfig, out: str | os.PathLike, command: str = "",
          progress: bool = True, say: Say | None = None,
          overwrite: bool = False) -> dict[str, Any]:
    """Train a detector (see the module docstring) into the directory ``out``; returns the
    ``meta.json`` content.

    :param cfg: the training config.
    :param out: the run directory (created).
    :param command: the command line that started the run (recorded).
    :param progress: show progress bars.
    :param say: where to print stage messages (default: nowhere).
    :param overwrite: replace an earlier run's outputs in ``out`` (deleted before this run
        writes) instead of refusing the directory.
    :raises FileExistsError: ``out`` holds an earlier run's outputs and not ``overwrite``
        (nothing done).
    :raises KeyboardInterrupt: interrupted before the first epoch ended (module docstring).
    """
    say = say or (lambda _msg: None)
    out = pathlib.Path(out)
    earlier = earlier_outputs(out)
    if earlier and not overwrite:
        raise FileExistsError(f"{out} holds an earlier detector training run "
                              f"({', '.join(earlier)})")
    t_start = time.perf_counter()
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    timings: dict[str, float] = {}

    # data: training frames, a share with the randomised look
    t0 = time.perf_counter()
    train_seeds = np.arange(cfg.train_seed, cfg.train_seed + cfg.n_train)
    randomized = np.random.default_rng([cfg.seed, 1]).random(cfg.n_train) < cfg.randomize_prob
    parts = []
    bar = _bar(cfg.n_train + cfg.n_val, "render", "frame", progress)
    from regrasp_env.detector_data import FrameRenderer

    renderer = FrameRenderer(cfg.scenes)
    try:
        for seed, r in zip(train_seeds.tolist(), randomized, strict=True):
            parts.append(renderer.frame(seed, cfg.appearance if r else None))
            bar.update()
        train_frames = Frames.stack(parts)
        val_parts = []
        for seed in range(cfg.val_seed, cfg.val_seed + cfg.n_val):
            val_parts.append(renderer.frame(seed))
            bar.update()
        val_frames = Frames.stack(val_parts)
    finally:
        renderer.close()
        bar.close()
    timings["render_s"] = time.perf_counter() - t0
    say(f"rendered {len(train_frames)} training and {len(val_frames)} validation frames in "
        f"{timings['render_s']:.0f} s")

    # the network and the optimiser
    net = det.HeatmapNet(cfg.net).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    n_images = 2 * len(train_frames)
    steps_per_epoch = max(n_images // cfg.batch_size, 1)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.learning_rate,
                            weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs * steps_per_epoch)
    rows: list[dict[str, Any]] = []
    best: dict[str, Any] = {"score": -math.inf}
    out.mkdir(parents=True, exist_ok=True)
    for name in earlier_outputs(out):
        (out / name).unlink()
    if earlier:
        say(f"replaced an earlier run's outputs in {out}: {', '.join(earlier)}")
    interrupted: int | None = None
    with open(out / "log.csv", "w", newline="") as fh:
        csv.DictWriter(fh, LOG_FIELDS).writeheader()
    t0 = time.perf_counter()
    bar = _bar(cfg.epochs * steps_per_epoch, "train", "batch", progress)
    epoch = 0
    try:
        for epoch in range(1, cfg.epochs + 1):
            net.train()
            order = rng.permutation(n_images)
            losses = []
            for i in range(steps_per_epoch):
                idx = order[i * cfg.batch_size:(i + 1) * cfg.batch_size]
                x, t = make_batch(train_frames, idx, cfg, rng, randomized)
                loss = heatmap_loss(net(x.contiguous(memory_format=torch.channels_last)), t,
                                    cfg.focal_beta)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                losses.append(float(loss.detach()))
                bar.update()
                if i % 20 == 0:
                    bar.set_postfix(epoch=epoch, loss=f"{np.mean(losses[-20:]):.4f}")
            detector = det.Detector(net, cfg.net.replace(threads=None))
            val = ev.accuracy(ev.detect_frames(detector, val_frames), val_frames)
            net.train()
            score = ev.score(val)
            row = {"epoch": epoch, "wall_s": round(time.perf_counter() - t_start, 1),
                   "loss": float(np.mean(losses)), "val_median_px": val["median_px"],
                   "val_p95_px": val["p95_px"], "val_frac_over_5px": val["frac_over_5px"],
                   "val_miss_rate": val["miss_rate"], "val_swap_rate": val["swap_rate"],
                   "val_score": score, "lr": float(sched.get_last_lr()[0])}
            rows.append(row)
            with open(out / "log.csv", "a", newline="") as fh:
                csv.DictWriter(fh, LOG_FIELDS).writerow(
                    {k: round(v, 6) if isinstance(v, float) else v for k, v in row.items()})
            say(f"epoch {epoch}: loss {row['loss']:.4f}, validation median "
                f"{val['median_px']:.2f} px, p95 {val['p95_px']:.2f} px, miss "
                f"{val['miss_rate']:.3f}, swaps {val['swap_rate']:.3f}")
            if score > best["score"]:
                best = {"score": score, "epoch": epoch,
                        "state": {k: v.detach().clone() for k, v in net.state_dict().items()}}
    except KeyboardInterrupt:
        interrupted = epoch
        if "state" not in best:
            (out / "log.csv").unlink()
            raise
        say(f"interrupted in epoch {epoch}: finishing with the best of the {len(rows)} "
            f"epochs done (epoch {best['epoch']})")
    finally:
        bar.close()
    timings["train_s"] = time.perf_counter() - t0

    # the best epoch, its threshold, the records
    net.load_state_dict(best["state"])
    net.eval()
    detector = det.Detector(net, cfg.net.replace(threads=None))
    raw = ev.detect_frames(detector, val_frames, threshold=0.0)
    sweep = {float(th): ev.accuracy(ev.apply_threshold(raw, th), val_frames)
             for th in cfg.thresholds}
    threshold = max(sweep, key=lambda th: ev.score(sweep[th]))
    final_cfg = cfg.net.replace(threshold=threshold)
    val = sweep[threshold]
    model = det.save_checkpoint(out / "model.pt", net, final_cfg,
                                extra={"best_epoch": best["epoch"]})
    cfg.save_yaml(out / "config.yaml")
    _plot_curve(rows, out / "curve.png")
    ev.plot_examples(detector.replace(threshold=threshold), val_frames, out / "examples.png")
    timings["total_s"] = time.perf_counter() - t_start
    meta = {
        "command": command, "seed": cfg.seed,
        "train_seeds": [int(train_seeds[0]), int(train_seeds[-1])],
        "val_seeds": [cfg.val_seed, cfg.val_seed + cfg.n_val - 1],
        "versions": library_versions(), "config": cfg.to_dict(),
        "n_parameters": det.n_parameters(net), "checkpoint_bytes": model.stat().st_size,
        "best_epoch": best["epoch"], "threshold": threshold,
        "validation": val, "threshold_sweep": {str(k): ev.score(v) for k, v in sweep.items()},
        "data": {"train_frames": len(train_frames),
                 "train_randomized": int(randomized.sum()),
                 "train_visible_fraction": float(train_frames.visible.mean()),
                 "train_tools_in_view": float(train_frames.tools.mean()),
                 "val_frames": len(val_frames)},
        "timings_s": timings,
    }
    if interrupted is not None:
        meta["interrupted"] = {"epoch": interrupted, "epochs_done": len(rows)}
    if earlier:
        meta["replaced"] = earlier
    with open(out / "meta.json", "w") as fh:
        json.dump(json_ready(meta), fh, indent=1, default=_json_default)
    return meta


__all__ = ["DetectorTrainConfig", "LOG_FIELDS", "OUTPUTS", "apply_overrides", "earlier_outputs",
           "heatmap_loss", "library_versions", "make_batch", "needle_crop", "train"]
