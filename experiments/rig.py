"""How much the exact joints reveal of the arms' relative pose across episodes (the rig check).

Every reset of ``NeedleRegrasp-v0`` puts the arms' bases (their remote centres of motion) at the
same camera-frame poses unless ``base_jitter_pos_m`` / ``base_jitter_rot_rad`` move them. With a
fixed rig the relative pose of the two end-effectors is a fixed function of the exact joints
``(q1, q2)``, ``inv(H_c_b1 fk(q1)) H_c_b2 fk(q2)``, so anything that learns over many episodes
(a network with the joints among its inputs, trained on the true outcome) can learn the
camera-to-arm calibration and no longer needs the noisy detections that the paper's setting says
are all the robot knows (DESIGN Sec. 4). :func:`calibration_probe` measures it: a small network
regressed from ``(q1, q2)`` alone onto the true relative position, trained on some episodes and
tested on others, beside the single-frame detection's error and the spread of the truth.

Nothing here is used by the policies: it is the measurement behind the jitter option and its
documentation (``docs/results/rig.md``, ``python scripts/rig.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from regrasp_env import geometry as geo
from regrasp_env import observation as ob


def rms_norm(v: np.ndarray) -> float:
    """The norm of per-axis rms values."""
    return float(math.sqrt(float(np.sum(np.asarray(v) ** 2))))


@dataclass(frozen=True)
class ProbeResult:
    """Held-out errors (mm): rms per axis of PSM1's end-effector frame, and the spread (sd) of the
    truth per axis."""

    rig: str
    learned_rms: np.ndarray
    detection_rms: np.ndarray
    spread: np.ndarray
    train_samples: int
    test_samples: int

    def row(self) -> list[str]:
        return [self.rig, f"{rms_norm(self.learned_rms):.2f}",
                f"{rms_norm(self.detection_rms):.2f}", f"{rms_norm(self.spread):.2f}",
                str(self.train_samples), str(self.test_samples)]


def collect(env, episodes: int, steps: int, seed: int,
            progress: Callable[[], None] | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Samples of ``(q1, q2)`` (12), the true relative position of PSM2 in PSM1's frame (mm),
    its single-frame detection (mm) and the episode index: ``steps`` per episode, after the reset
    and after small random motions of both arms (drawn from ``seed``)."""
    u = env.unwrapped
    rng = np.random.default_rng(seed)
    q, true, det, ep = [], [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        for _ in range(steps):
            o = ob.decode_dict(obs)
            T = geo.invert_transform(u.psms[0].H_c_e) @ u.psms[1].H_c_e
            q.append(np.r_[o["q1"], o["q2"]])
            true.append(T[:3, 3] * 1e3)
            det.append(np.asarray(o["ee2_in_ee1_pos"], dtype=float) * 1e3)
            ep.append(i)
            a = np.zeros(env.action_space.shape, dtype=np.float32)
            a[:12] = rng.uniform(-0.5, 0.5, 12)
            obs, *_ = env.step(a)
        if progress is not None:
            progress()
    return np.array(q), np.array(true), np.array(det), np.array(ep)


def fit_predict(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, seed: int = 0,
                epochs: int = 4000, hidden: int = 128) -> np.ndarray:
    """A two-layer tanh network, full-batch Adam on the standardised data; its predictions."""
    import torch as th

    mu, sd = x_train.mean(0), x_train.std(0) + 1e-9
    ym, ys = y_train.mean(0), y_train.std(0) + 1e-9
    th.manual_seed(seed)
    net = th.nn.Sequential(th.nn.Linear(x_train.shape[1], hidden), th.nn.Tanh(),
                           th.nn.Linear(hidden, hidden), th.nn.Tanh(),
                           th.nn.Linear(hidden, y_train.shape[1]))
    opt = th.optim.Adam(net.parameters(), lr=3e-3)
    xt = th.tensor((x_train - mu) / sd, dtype=th.float32)
    yt = th.tensor((y_train - ym) / ys, dtype=th.float32)
    for _ in range(epochs):
        opt.zero_grad()
        loss = ((net(xt) - yt) ** 2).mean()
        loss.backward()
        opt.step()
    with th.no_grad():
        out = net(th.tensor((x_test - mu) / sd, dtype=th.float32)).numpy()
    return out * ys + ym


def calibration_probe(env, rig: str, episodes: int = 400, steps: int = 5, seed: int = 0,
                      test_fraction: float = 0.2, epochs: int = 4000,
                      progress: Callable[[], None] | None = None) -> ProbeResult:
    """Train on the first episodes, test on the last ``test_fraction`` of them (no episode on
    both sides)."""
    q, true, det, ep = collect(env, episodes, steps, seed, progress)
    n_test = max(1, int(round(test_fraction * episodes)))
    test = ep >= episodes - n_test
    pred = fit_predict(q[~test], true[~test], q[test], seed=seed, epochs=epochs)

    def rms(e: np.ndarray) -> np.ndarray:
        return np.sqrt(np.mean(e ** 2, axis=0))

    return ProbeResult(rig, rms(pred - true[test]), rms(det[test] - true[test]),
                       true[test].std(0), int((~test).sum()), int(test.sum()))


def markdown(results: list[ProbeResult], ee_pos_mm: float, ee_rot_deg: float,
             command: str) -> str:
    head = ("| rig | learned from (q1, q2), rms (mm) | one detection, rms (mm) | spread of the "
            "truth, sd (mm) | train samples | test samples |")
    lines = [head, "|" + "---|" * 6]
    lines += ["| " + " | ".join(r.row()) + " |" for r in results]
    return "\n".join([
        "# The rig check: what the exact joints reveal of the arms' relative pose",
        "",
        f"`{command}`",
        "",
        f"Held-out error of PSM2's position in PSM1's end-effector frame (the norm of the three "
        f"axes' rms), learned from the exact joints alone, beside one frame's detection at "
        f"{ee_pos_mm:g} mm / {ee_rot_deg:g} deg EE noise and the spread of the true relative "
        f"position over the test episodes. Train and test episodes are disjoint.",
        "",
        *lines,
        "",
    ])
