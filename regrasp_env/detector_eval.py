"""Accuracy of the keypoint detector against the analytic projection
(``scripts/eval_detector.py`` is its command line; ``docs/results/detector.md`` its report).

Per point and image, over labelled :class:`regrasp_env.detector_data.Frames`:

* a point is **detected** when the detector reports it visible, and **seen** when the label says
  it is (:func:`regrasp_env.detector_data.keypoint_visibility`);
* its **error** is the distance (px) of the detection from the analytic projection of the true
  keypoint, defined for every detected point, also where a jaw hides it (a detection behind a jaw
  at the right place is harmless);
* ``median_px``, ``p95_px``, ``frac_over_5px``: over all detected points (what a tracker gets);
* ``swap_rate``: detected end points (tail, tip) closer to the other end's projection than to
  their own and more than 5 px off: the tip taken for the tail or back;
* ``miss_rate``: seen points that are not detected; ``false_rate``: detected points that are not
  seen (hidden or outside the image);
* ``median_px_ends`` and ``median_px_body``: the median error of the tail and tip, and of the
  three points between (which sit at given fractions of the needle's length, with nothing on the
  wire to mark them: their error runs mostly along the wire); ``median_px_body_to_arc``,
  ``p95_px_body_to_arc``: the body points' distance from the projected needle (the error across
  the wire, which is what the trackers' likelihood uses for them);
* ``good_rate``: seen points detected within 3 px, per seen point;
* ``on_tool_rate`` (when the frames carry label maps): detected points off by more than 5 px
  whose pixel shows a tool: a jaw or the shaft taken for the needle.

:func:`score` is what training and the threshold choice maximise: per seen point, the points
found within 3 px less twice the detections off by more than 5 px (a wild point costs a tracker
more than a missed one; detecting nothing scores 0).
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from regrasp_env.detector import STRIDE
from regrasp_env.detector_data import LABEL_TOOLS, Frames

WILD_PX = 5.0
"""A detection this far (px) from the truth counts as wild."""

GOOD_PX = 3.0
"""A detection this close (px) counts as good in :func:`score`."""

TAIL, TIP = 0, -1


@dataclass
class Detections:
    """The detector's output on frames: ``uv (N, 2, K, 2)`` (NaN where not detected),
    ``visible (N, 2, K)``, ``confidence (N, 2, K)``, and the peak locations ``peak_uv`` (also
    where under the threshold); ``placed (N, 2, K)``: the points the arc fit places well enough
    along the wire to report (``Detector.placed``), whatever the threshold."""

    uv: np.ndarray
    visible: np.ndarray
    confidence: np.ndarray
    peak_uv: np.ndarray
    decoded_uv: np.ndarray | None = None
    """The heatmap peaks before the arc fit (for the stereo row check), if it moved them."""
    placed: np.ndarray | None = None


def detect_frames(detector: Any, frames: Frames, threshold: float | None = None,
                  batch: int = 2) -> Detections:
    """Run ``detector`` (a :class:`regrasp_env.detector.Detector`) on every stereo pair.

    :param threshold: the confidence threshold (``None``: the detector's own).
    :param batch: images per forward pass (2: one stereo pair, as in the environment).
    """
    imgs = frames.images.reshape(-1, *frames.images.shape[2:])
    fit = bool(getattr(detector.config, "arc_fit", False))
    peaks, decoded, confs, placed = [], [], [], []
    for i in range(0, len(imgs), batch):
        uv, conf = detector.locate(imgs[i:i + batch], arc_fit=False)
        decoded.append(uv)
        confs.append(conf)
        if fit:
            refined, along = detector.refine_std(uv, conf)
            peaks.append(refined)
            placed.append(detector.placed(along))
        else:
            peaks.append(uv)
    shape = frames.uv.shape
    peak_uv = np.concatenate(peaks).reshape(shape)
    decoded_uv = np.concatenate(decoded).reshape(shape) if fit else None
    conf = np.concatenate(confs).reshape(shape[:-1])
    th = detector.config.threshold if threshold is None else threshold
    placed_all = np.concatenate(placed).reshape(shape[:-1]) if fit else None
    return apply_threshold(Detections(peak_uv, conf >= th, conf, peak_uv, decoded_uv,
                                      placed_all), th, detector.config.stereo_check_px)


def apply_threshold(d: Detections, threshold: float, stereo_check_px: float | None = None
                    ) -> Detections:
    """The detections with another confidence threshold (and the optional row check of
    :class:`regrasp_env.detector.DetectorConfig`)."""
    vis = d.confidence >= threshold
    if d.placed is not None:
        vis &= d.placed
    if stereo_check_px is not None:
        rows = (d.peak_uv if d.decoded_uv is None else d.decoded_uv)[..., 1]
        both = vis[:, 0] & vis[:, 1]
        bad = both & (np.abs(rows[:, 0] - rows[:, 1]) > stereo_check_px)
        vis[:, 0] &= ~bad
        vis[:, 1] &= ~bad
    uv = d.peak_uv.copy()
    uv[~vis] = np.nan
    return Detections(uv, vis, d.confidence, d.peak_uv, d.decoded_uv, d.placed)


def _rate(num: float, den: float) -> float:
    return float(num) / float(den) if den else math.nan


def accuracy(d: Detections, frames: Frames) -> dict[str, Any]:
    """The figures of the module docstring (floats; NaN where undefined) and the counts."""
    det, seen = d.visible, frames.visible
    err = np.linalg.norm(d.peak_uv - frames.uv, axis=-1)
    e = err[det]
    wild = det & (err > WILD_PX)
    ends = [TAIL, TIP]
    other = frames.uv[..., ends[::-1], :]
    err_other = np.linalg.norm(d.peak_uv[..., ends, :] - other, axis=-1)
    end_det = det[..., ends]
    swapped = end_det & (err_other < err[..., ends]) & (err[..., ends] > WILD_PX)
    out: dict[str, Any] = {
        "frames": int(len(frames)), "points": int(det.size), "seen": int(seen.sum()),
        "detected": int(det.sum()),
        "median_px": float(np.median(e)) if e.size else math.nan,
        "p95_px": float(np.percentile(e, 95)) if e.size else math.nan,
        "frac_over_5px": _rate(wild.sum(), det.sum()),
        "swap_rate": _rate(swapped.sum(), end_det.sum()),
        "miss_rate": _rate((seen & ~det).sum(), seen.sum()),
        "false_rate": _rate((det & ~seen).sum(), det.sum()),
        "median_px_seen": float(np.median(err[det & seen])) if (det & seen).any() else math.nan,
        "good_rate": _rate((det & seen & (err <= GOOD_PX)).sum(), seen.sum()),
    }
    if frames.arc is not None:
        body = np.zeros_like(det)
        body[..., 1:-1] = det[..., 1:-1]
        dist = arc_distance(d.peak_uv, frames.arc)
        out["median_px_ends"] = (float(np.median(err[..., ends][det[..., ends]]))
                                 if det[..., ends].any() else math.nan)
        out["median_px_body"] = float(np.median(err[body])) if body.any() else math.nan
        out["median_px_body_to_arc"] = (float(np.median(dist[body])) if body.any()
                                        else math.nan)
        out["p95_px_body_to_arc"] = (float(np.percentile(dist[body], 95)) if body.any()
                                     else math.nan)
    if frames.labels is not None:
        on_tool = np.zeros_like(wild)
        idx = np.argwhere(wild)
        H, W = frames.labels.shape[2:]
        for n, c, k in idx:
            u, v = d.peak_uv[n, c, k]
            col, row = min(max(int(u), 0), W - 1), min(max(int(v), 0), H - 1)
            on_tool[n, c, k] = frames.labels[n, c, row, col] in LABEL_TOOLS
        out["on_tool_rate"] = _rate(on_tool.sum(), det.sum())
    out["score"] = score(out)
    return out


def arc_distance(uv: np.ndarray, arc: np.ndarray) -> np.ndarray:
    """Distance (px) of points ``uv (..., K, 2)`` from the polyline ``arc (..., A, 2)`` (the
    projected needle): the error across the wire, which is what the trackers' likelihood uses
    for the body points (their conic residual), unlike the error along it."""
    a, b = arc[..., None, :-1, :], arc[..., None, 1:, :]     # (..., 1, A-1, 2)
    p = uv[..., :, None, :]                                   # (..., K, 1, 2)
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    q = a + t[..., None] * ab
    return np.sqrt(((p - q) ** 2).sum(-1)).min(axis=-1)


def score(metrics: Mapping[str, Any]) -> float:
    """Training's selection score (see the module docstring); higher is better."""
    good = float(np.nan_to_num(metrics["good_rate"], nan=0.0))
    wild = float(np.nan_to_num(metrics["frac_over_5px"], nan=0.0)) * metrics["detected"]
    return good - 2.0 * wild / max(int(metrics["seen"]), 1)


def evaluate_sets(detector: Any, sets: Mapping[str, Frames]) -> dict[str, dict[str, Any]]:
    """:func:`accuracy` of ``detector`` on each named set of frames."""
    return {name: accuracy(detect_frames(detector, frames), frames)
            for name, frames in sets.items()}


def time_detector(detector: Any, images: np.ndarray, repeats: int = 50) -> dict[str, float]:
    """Wall time (ms) of :meth:`regrasp_env.detector.Detector.detect` on stereo pairs
    ``images (N, 2, H, W, 3)`` (cycled; the first calls, which trace the network, excluded):
    median, 10th and 90th percentile."""
    import time

    pairs = images.reshape(-1, 2, *images.shape[-3:])
    for i in range(3):
        detector.detect(pairs[i % len(pairs)])
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        detector.detect(pairs[i % len(pairs)])
        times.append(1e3 * (time.perf_counter() - t0))
    return {"median_ms": float(np.median(times)), "p10_ms": float(np.percentile(times, 10)),
            "p90_ms": float(np.percentile(times, 90))}


# ------------------------------------------------------------------------------ reports
TABLE_COLUMNS = (("frames", "frames", "{:d}"), ("detected", "points detected", "{:d}"),
                 ("median_px", "median px", "{:.2f}"), ("p95_px", "95th pct px", "{:.2f}"),
                 ("frac_over_5px", "> 5 px", "{:.3f}"), ("swap_rate", "tip/tail swaps",
                                                          "{:.3f}"),
                 ("miss_rate", "miss rate", "{:.3f}"), ("false_rate", "hidden but detected",
                                                        "{:.3f}"),
                 ("median_px_ends", "median px tail/tip", "{:.2f}"),
                 ("median_px_body_to_arc", "median px body to wire", "{:.2f}"))


def markdown_table(results: Mapping[str, Mapping[str, Any]]) -> str:
    """One row per evaluation set (``results[name]`` from :func:`accuracy`)."""
    head = "| set | " + " | ".join(c[1] for c in TABLE_COLUMNS) + " |"
    rule = "|---|" + "---:|" * len(TABLE_COLUMNS)
    lines = [head, rule]
    for name, m in results.items():
        cells = []
        for key, _, fmt in TABLE_COLUMNS:
            v = m.get(key, math.nan)
            cells.append("n/a" if isinstance(v, float) and math.isnan(v) else fmt.format(v))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def error_model(m: Mapping[str, Any]) -> str:
    """One sentence: what share of the detections a tracker gets are wild, swapped, on a tool
    or of hidden points, and how many seen points are missed."""
    parts = [f"{100 * m['frac_over_5px']:.1f}% of the detections are off by more than 5 px"]
    if "on_tool_rate" in m:
        parts.append(f"{100 * m['on_tool_rate']:.1f}% are wild and lie on a tool")
    parts.append(f"{100 * m['swap_rate']:.1f}% of the detected tips and tails are swapped")
    parts.append(f"{100 * m['false_rate']:.1f}% are points the label calls hidden")
    parts.append(f"{100 * m['miss_rate']:.1f}% of the seen points are missed")
    return "; ".join(parts) + "."


def _fit_words(cfg: Any) -> str:
    if not getattr(cfg, "arc_fit", False):
        return "body points as decoded"
    size = ("" if cfg.arc_radius_over_baseline is None
            else ", its size from the stereo disparity")
    check = ("" if getattr(cfg, "max_along_std_px", None) is None else
             f"; a body point that the fit places along the wire only to a standard error above "
             f"{cfg.max_along_std_px:g} px is withheld (not detected)")
    return f"body points read off the arc fitted to each stereo pair{size}{check}"


def report(results: Mapping[str, Mapping[str, Any]], timing: Mapping[str, float],
           detector: Any, command: str, figure: str | None = None) -> str:
    """``docs/results/detector.md``: the table, the error model per set, the definitions, the
    inference time and the command."""
    cfg = detector.config
    lines = ["# Keypoint detector: accuracy against the analytic projection", "",
             f"Checkpoint `{pathlib.Path(detector.source).name if detector.source else '?'}` "
             f"(channels {list(cfg.channels)}, stride {STRIDE}, confidence threshold "
             f"{cfg.threshold:g}, {_fit_words(cfg)}), on held-out seeds, the environment's "
             "look unless stated.",
             "", markdown_table(results), ""]
    lines += target_lines(results) + ["Error model (what a tracker's likelihood must tolerate):",
                                      ""]
    for name, m in results.items():
        lines.append(f"* {name}: {error_model(m)}")
    lines += ["", "Definitions (`regrasp_env/detector_eval.py`): per point and image; errors in "
              "px against the analytic projection of the true keypoint, over the detected "
              "points (also where a jaw hides the point); *> 5 px*: share of detections off by "
              "more; *tip/tail swaps*: detected ends nearer the other end's projection and off "
              "by more than 5 px; *median px tail/tip*: the ends' error; *median px body to "
              "wire*: the three body points' distance from the projected needle (their error "
              "across the wire, what the likelihood uses; along the wire nothing marks them); "
              "*miss rate*: seen points not detected; *hidden but detected*: "
              "detections of points the label calls hidden (a pixel within 1.5 px of the "
              "projection must show the needle next to the point). *tools in view*: the arms "
              "moved as in an episode (PSM1 carrying the needle, PSM2 approaching or grasping "
              "it); *reset frames*: the scenes exactly as reset leaves them; *scripted "
              "episodes*: every 5th frame of scripted-planner episodes (oracle tracker); "
              "*tools out of view*: the bare needle; *randomised look*: the training "
              "randomisation (light, background, colours) on held-out seeds, without blur or "
              "noise.", "",
              f"Inference (`Detector.detect`, one 256x256 stereo pair, batch 2, "
              f"{cfg.threads or 'torch default'} thread(s)): median "
              f"{timing['median_ms']:.2f} ms (10th-90th percentile {timing['p10_ms']:.2f}-"
              f"{timing['p90_ms']:.2f} ms) with a 1-minute load average of "
              f"{timing.get('load_average_1min', math.nan):.1f} on the 2-core machine.", "",
              f"Reproduce: `{command}`", ""]
    if figure:
        lines += [f"![example detections]({figure})", "",
                  "Green: detections within 5 px (labelled with the keypoint index, 0 tail .. "
                  "4 tip); red: off by more; magenta: a seen point that was missed; amber "
                  "crosses: the truth. Top row: the best frames; bottom row: the worst.", ""]
    return "\n".join(lines)


TARGET_MEDIAN_PX, TARGET_P95_PX = 1.0, 3.0
"""The issue's accuracy targets (median and 95th percentile, px)."""


def target_lines(results: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Whether each set meets the targets (a markdown paragraph)."""
    out = [f"Targets: median <= {TARGET_MEDIAN_PX:g} px and 95th percentile <= "
           f"{TARGET_P95_PX:g} px."]
    for name, m in results.items():
        med, p95 = m["median_px"], m["p95_px"]
        verdict = ("both met" if med <= TARGET_MEDIAN_PX and p95 <= TARGET_P95_PX else
                   "median met, 95th percentile not" if med <= TARGET_MEDIAN_PX else
                   "95th percentile met, median not" if p95 <= TARGET_P95_PX else "neither met")
        out.append(f"*{name}*: {verdict} ({med:.2f} / {p95:.2f} px).")
    out[-1] += (" The largest errors are the body points' positions along the wire (nothing "
                "marks them there; the likelihood uses only their distance to the wire, see "
                "the last column) where a jaw hides an end, and points next to a closing jaw; "
                "the along-wire check withholds the worst placed of them, at the cost of a "
                "higher miss rate (compare the rows without it).")
    return [" ".join(out), ""]


def _draw(img: np.ndarray, d: Detections, frames: Frames, n: int, cam: int) -> np.ndarray:
    import cv2

    out = img.copy()
    for k in range(frames.uv.shape[2]):
        tu, tv = frames.uv[n, cam, k]
        if np.all(np.isfinite([tu, tv])):
            p = (int(round(tu - 0.5)), int(round(tv - 0.5)))
            cv2.drawMarker(out, p, (255, 200, 0), cv2.MARKER_CROSS, 5, 1)
        if d.visible[n, cam, k]:
            u, v = d.uv[n, cam, k]
            err = math.hypot(u - tu, v - tv)
            color = (40, 230, 40) if err <= WILD_PX else (255, 40, 40)
            cv2.circle(out, (int(round(u - 0.5)), int(round(v - 0.5))), 3, color, 1,
                       cv2.LINE_AA)
            cv2.putText(out, str(k), (int(u) + 3, int(v) - 3), cv2.FONT_HERSHEY_PLAIN, 0.8,
                        color, 1)
        elif frames.visible[n, cam, k]:
            cv2.circle(out, (int(round(tu - 0.5)), int(round(tv - 0.5))), 4, (255, 0, 255), 1)
    return out


def plot_examples(detector: Any, frames: Frames, path: str | pathlib.Path, n_good: int = 4,
                  n_bad: int = 4, title: str = "") -> None:
    """A figure of example detections (left images): the ``n_good`` frames with the smallest
    and the ``n_bad`` with the largest worst error or most misses (one frame per seed). Green
    circles: detections within 5 px (with the keypoint index, 0 tail .. 4 tip); red: off by
    more; magenta: a seen point that was missed; amber crosses: the truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = detect_frames(detector, frames)
    err = np.linalg.norm(d.peak_uv - frames.uv, axis=-1)
    worst = np.where(d.visible, err, 0.0).max(axis=(1, 2))
    misses = (frames.visible & ~d.visible).sum(axis=(1, 2))
    badness = worst + 3.0 * misses
    order = np.argsort(badness, kind="stable")

    def distinct(idx: np.ndarray, n: int) -> list[int]:
        """The first ``n`` frames of ``idx`` with distinct seeds (episode frames share one)."""
        out: list[int] = []
        used: set[int] = set()
        for i in idx.tolist():
            if int(frames.seeds[i]) not in used:
                used.add(int(frames.seeds[i]))
                out.append(int(i))
            if len(out) == n:
                break
        return out

    pick = [(i, "good") for i in distinct(order, n_good)]
    pick += [(i, "bad") for i in distinct(order[::-1], n_bad)]
    cols = 4
    rows = math.ceil(len(pick) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.4 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (n, kind) in zip(axes.ravel(), pick, strict=False):
        ax.imshow(_draw(frames.images[n, 0], d, frames, n, 0))
        ax.set_title(f"{kind}: seed {frames.seeds[n]}, worst {worst[n]:.1f} px, "
                     f"{misses[n]} missed", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


__all__ = ["TARGET_MEDIAN_PX", "TARGET_P95_PX", "Detections", "WILD_PX", "accuracy",
           "arc_distance", "apply_threshold", "detect_frames", "error_model", "evaluate_sets",
           "markdown_table", "plot_examples", "report", "score", "target_lines",
           "time_detector"]
