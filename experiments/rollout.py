"""A rollout video: one episode of a policy in ``NeedleRegrasp-v0``, rendered frame by frame.

Each frame (:func:`compose_frame`) is the left endoscope image, enlarged, with the detected
keypoints (green; hollow when flagged invisible), the tracker's estimated needle (magenta) and
the true needle (amber) drawn over it, above a panel with the tracking error of the needle pose
relative to PSM1's end-effector so far (position in mm, orientation in deg: what regrasping
needs) and the policy's phase, the step and the outcome. :func:`record_rollout` runs the episode
(``render_mode="rgb_array"``, ``info_level="full"``) and returns the frames and a summary;
:func:`write_video` writes them as ``.gif`` (Pillow), ``.mp4`` (OpenCV's ``mp4v``) or a
directory of PNGs, and :func:`write_still` one frame as PNG (the README's). Both write under a
temporary name beside the target and move it into place when it is complete
(:class:`experiments.store.Staging`; pass one ``stage`` to both to move the video and the still
together), so a write stopped halfway (Ctrl-C, an error) leaves no file; a frames directory
written again holds exactly the new episode's frames (the earlier ``frame_*.png`` are replaced,
other files in it are left alone).

The policy's phase is the scripted planner's (``policy.phase``; for the learned policy the phase
of the planner it corrects, ``policy.inputs.planner.phase``); other policies show none.
"""

from __future__ import annotations

import contextlib
import math
import pathlib
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from experiments.store import Staging

VIDEO_SUFFIXES = (".gif", ".mp4")
"""The video formats :func:`write_video` writes (a path without a media suffix: a directory of
PNGs)."""

OTHER_MEDIA_SUFFIXES = (".avi", ".mov", ".mkv", ".webm", ".wmv", ".m4v", ".mpg", ".mpeg",
                        ".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".apng")
"""Suffixes of videos and images :func:`write_video` does not write: an output path ending in
one is refused (:func:`check_video_path`) rather than made a directory of that name."""

FRAME_NAME = re.compile(r"frame_\d{4,}\.png")
"""The names of the frames :func:`write_video` writes into a directory (``frame_0000.png``, ...):
those a rerun into the same directory replaces."""

SCALE = 2
"""The left image (256 px) is enlarged this many times."""
PANEL_HEIGHT = 150
"""Height (px) of the panel under the image."""
FPS = 10
"""Frames per second of the video (one environment step per frame)."""

AMBER = (255, 191, 0)
MAGENTA = (255, 0, 255)
WHITE = (235, 235, 235)
GREY = (120, 120, 120)
CYAN = (0, 200, 255)


@dataclass
class Rollout:
    """The frames of one episode and what happened in it."""

    frames: list[np.ndarray] = field(default_factory=list)
    errors: list[tuple[float, float]] = field(default_factory=list)
    """Per step: relative position error (mm), relative orientation error (deg)."""
    phases: list[str] = field(default_factory=list)
    success: bool = False
    failure_reason: str | None = None
    steps: int = 0

    def summary(self) -> dict[str, Any]:
        return {"success": self.success, "failure_reason": self.failure_reason,
                "steps": self.steps, "frames": len(self.frames)}


def check_video_path(path: pathlib.Path, flag: str = "--out") -> None:
    """Refuse an output path that names a media file of a format not written here.

    :raises ValueError: ``path`` ends in one of :data:`OTHER_MEDIA_SUFFIXES`.
    """
    suffix = pathlib.Path(path).suffix.lower()
    if suffix in OTHER_MEDIA_SUFFIXES:
        raise ValueError(f"{flag} {path}: {suffix} is not written here; use .gif or .mp4 for a "
                         f"video, or a path without a suffix for a directory of PNG frames")


def policy_phase(policy: Any) -> str:
    """The policy's current phase (see the module docstring), or ``""``."""
    phase = getattr(policy, "phase", None)
    if phase is None:
        planner = getattr(getattr(policy, "inputs", None), "planner", None)
        phase = getattr(planner, "phase", None)
    return str(phase) if phase is not None else ""


def _error(info: dict[str, Any]) -> tuple[float, float]:
    err = info.get("tracking_error")
    if not err:
        return (math.nan, math.nan)
    return (1e3 * float(err["rel_pos_m"]), math.degrees(float(err["rel_rot_rad"])))


def compose_frame(stereo: np.ndarray, errors: Sequence[tuple[float, float]], phase: str,
                  step: int, max_steps: int, status: str, title: str) -> np.ndarray:
    """One video frame: the left image of ``stereo`` (``(H, 2 W, 3)`` uint8) enlarged
    :data:`SCALE` times, over a :data:`PANEL_HEIGHT` panel with the error curves so far (x: step
    0 .. ``max_steps``), the phase, the step and ``status``.

    :return: ``(SCALE H + PANEL_HEIGHT, SCALE W, 3)`` uint8 (RGB).
    """
    import cv2

    h, w2 = stereo.shape[:2]
    left = np.ascontiguousarray(stereo[:, : w2 // 2])
    big = cv2.resize(left, (SCALE * left.shape[1], SCALE * h), interpolation=cv2.INTER_NEAREST)
    W = big.shape[1]
    panel = np.full((PANEL_HEIGHT, W, 3), 24, dtype=np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(big, title, (8, 20), font, 0.5, WHITE, 1, cv2.LINE_AA)
    for k, (label, colour) in enumerate((("truth", AMBER), ("estimate", MAGENTA),
                                         ("keypoints", (0, 255, 0)))):
        cv2.putText(big, label, (8 + 95 * k, big.shape[0] - 10), font, 0.45, colour, 1,
                    cv2.LINE_AA)
    # error curves: position (mm, 0..5) and orientation (deg, 0..50) on one axis
    x0, x1, y0, y1 = 44, W - 10, 30, PANEL_HEIGHT - 22
    cv2.rectangle(panel, (x0, y0), (x1, y1), GREY, 1)
    for frac, lab in ((0.0, "0"), (0.5, "2.5/25"), (1.0, "5/50")):
        y = int(y1 - frac * (y1 - y0))
        cv2.putText(panel, lab, (2, y + 4), font, 0.3, GREY, 1, cv2.LINE_AA)
    scale = (5.0, 50.0)
    for j, colour in ((0, CYAN), (1, MAGENTA)):
        pts = [(int(x0 + (x1 - x0) * (t + 1) / max(max_steps, 1)),
                int(y1 - min(e[j] / scale[j], 1.0) * (y1 - y0)))
               for t, e in enumerate(errors) if math.isfinite(e[j])]
        if len(pts) > 1:
            cv2.polylines(panel, [np.array(pts, dtype=np.int32)], False, colour, 1, cv2.LINE_AA)
    last = next((e for e in reversed(errors) if math.isfinite(e[0])), None)
    err_text = (f"error rel. PSM1: {last[0]:.2f} mm, {last[1]:.1f} deg" if last
                else "no estimate")
    cv2.putText(panel, err_text, (x0, 14), font, 0.42, WHITE, 1, cv2.LINE_AA)
    cv2.putText(panel, "mm", (x1 - 70, 14), font, 0.4, CYAN, 1, cv2.LINE_AA)
    cv2.putText(panel, "deg", (x1 - 35, 14), font, 0.4, MAGENTA, 1, cv2.LINE_AA)
    info = f"step {step}/{max_steps}   phase: {phase or '-'}   {status}"
    cv2.putText(panel, info, (x0, PANEL_HEIGHT - 6), font, 0.42, WHITE, 1, cv2.LINE_AA)
    return np.concatenate([big, panel], axis=0)


def record_rollout(env: Any, policy: Any, seed: int, title: str = "") -> Rollout:
    """Run one episode of ``policy`` in ``env`` (made with ``render_mode="rgb_array"`` and
    ``info_level="full"``) from ``seed`` and render every step (the reset included).

    :raises ValueError: the environment does not render or does not report tracking errors.
    """
    base = env.unwrapped
    if getattr(base, "render_mode", None) != "rgb_array":
        raise ValueError("the rollout needs an environment made with render_mode='rgb_array'")
    if getattr(base, "info_level", "full") != "full":
        raise ValueError("the rollout needs an environment made with info_level='full'")
    max_steps = int(base.max_episode_steps)
    out = Rollout()
    obs, info = env.reset(seed=seed)
    policy.reset()
    out.frames.append(compose_frame(env.render(), out.errors, policy_phase(policy), 0,
                                    max_steps, "", title))
    while True:
        action = policy.act(obs)
        phase = policy_phase(policy)
        obs, _, terminated, truncated, info = env.step(action)
        out.steps += 1
        out.errors.append(_error(info))
        out.phases.append(phase)
        done = terminated or truncated
        status = ""
        if info.get("failure_reason"):
            status = f"failed: {info['failure_reason']}"
        elif info.get("is_success"):
            status = "success"
        out.frames.append(compose_frame(env.render(), out.errors, phase, out.steps, max_steps,
                                        status, title))
        if done:
            break
    out.success = bool(info.get("is_success"))
    out.failure_reason = None if out.success else (info.get("failure_reason") or "timeout")
    return out


def write_video(path: pathlib.Path, frames: Sequence[np.ndarray], fps: int = FPS,
                hold_last: int = 15, stage: Staging | None = None) -> None:
    """Write ``frames`` (RGB uint8) to ``path``: ``.gif`` or ``.mp4``; a path without a media
    suffix is a directory that receives ``frame_0000.png``, ... (replacing the
    :data:`FRAME_NAME` files of an earlier run there). The last frame is held ``hold_last``
    frames longer (videos only).

    :param stage: where to stage the output (moved into place when it ends; default: a staging
        of its own, moved into place on return).
    :raises ValueError: no frames, or a media suffix of another format (:func:`check_video_path`).
    :raises OSError: the file cannot be written (nothing is left of it).
    """
    import cv2

    path = pathlib.Path(path)
    check_video_path(path, "path")
    if not frames:
        raise ValueError("no frames to write")
    seq = list(frames) + [frames[-1]] * hold_last
    suffix = path.suffix.lower()
    with Staging() if stage is None else contextlib.nullcontext(stage) as st:
        if suffix == ".gif":
            from PIL import Image

            images = [Image.fromarray(f) for f in seq]
            images[0].save(st.file(path), format="GIF", save_all=True,
                           append_images=images[1:], duration=int(1000 / fps), loop=0,
                           optimize=True)
        elif suffix == ".mp4":
            h, w = frames[0].shape[:2]
            fourcc = cv2.VideoWriter.fourcc(*"mp4v")
            writer = cv2.VideoWriter(str(st.file(path)), fourcc, fps, (w, h))
            if not writer.isOpened():
                raise OSError(f"{path}: OpenCV cannot write mp4 here; use a .gif path")
            try:
                for f in seq:
                    writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
            finally:
                writer.release()
        else:
            tmp = st.directory(path, lambda name: FRAME_NAME.fullmatch(name) is not None)
            for i, f in enumerate(frames):
                name = f"frame_{i:04d}.png"
                if not cv2.imwrite(str(tmp / name), cv2.cvtColor(f, cv2.COLOR_RGB2BGR)):
                    raise OSError(f"{path / name}: cannot write the image")


def write_still(path: pathlib.Path, frame: np.ndarray, stage: Staging | None = None) -> None:
    """Write one frame (RGB uint8) as a PNG.

    :param stage: as for :func:`write_video`.
    """
    import cv2

    path = pathlib.Path(path)
    with Staging() if stage is None else contextlib.nullcontext(stage) as st:
        if not cv2.imwrite(str(st.file(path)), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: cannot write the image")


__all__ = ["FPS", "FRAME_NAME", "Rollout", "compose_frame", "policy_phase", "record_rollout",
           "write_still", "write_video"]
