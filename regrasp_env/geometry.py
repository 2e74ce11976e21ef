"""Needle geometry and the grasp (re)parameterization of an in-hand suture needle.

Pure numpy; every function is vectorised over leading batch dimensions.

Needle frame {n}
----------------
Origin at the circle centre, needle in the xy-plane. A needle point at angle ``g`` is

    p(g) = r [cos g, sin g, 0],   g in [pi/2, 3pi/2],

with the tip at ``g = pi/2`` and the tail (suture end) at ``g = 3pi/2``. The unit tangent is
``t(g) = [-sin g, cos g, 0]`` (it points from tail toward tip).

Grasp parameters (paper Sec. II-B, after Chiu et al., ICRA 2021)
-----------------------------------------------------------------
A stable grasp is fixed by four numbers ``(alpha, d, theta, phi)``: the grasped needle point is
``g = p(alpha)``, and ``(d, theta, phi)`` are the spherical coordinates, in {n} translated to ``g``,
of the end-effector (jaw pivot) origin ``b_e``::

    b_e - g = d [sin phi cos theta, sin phi sin theta, cos phi].

The end-effector's jaw axis passes through the grasped point (the paper's key property), so
``y_e = -(b_e - g) / d``. The jaws clamp the wire, hence the closing direction is orthogonal to the
wire tangent: ``x_e = normalize(y_e x t(alpha))`` and ``z_e = x_e x y_e``. These four numbers
therefore fix the whole 6-D pose ``H_n_e`` of the end-effector in the needle frame, and every such
pose is a contact grasp.

Reparameterization (paper Eq. (5))
----------------------------------
``s = (alpha, w, u, v)`` with ``w = d^3``, ``u = theta / (2 pi)``, ``v = (cos phi + 1) / 2``.
Uniform sampling of ``(w, u, v)`` in a box is uniform in volume of the spherical shell sector.
The feasible set G is the box::

    [alpha_min, alpha_max] x [d_min^3, d_max^3] x [theta_min/2pi, theta_max/2pi]
        x [(cos phi_max + 1)/2, (cos phi_min + 1)/2]

(paper Eq. (6)); being a box it is convex, so weighted means of feasible states are feasible.

Inverse map (paper Eqs. (10)-(14))
----------------------------------
From ``H_n_e`` the grasped point is the intersection of the ``y_e`` axis with the needle plane,
``b_g = b_e + beta y_e`` with ``beta = -b_e,z / y_e,z``; ``alpha = atan2(b_g,y, b_g,x)``; with
``b_g_e = b_e - b_g``: ``d = |b_g_e|``, ``theta = atan2(b_g_e,y, b_g_e,x)``,
``phi = arccos(b_g_e,z / d)``. The map is a projection: the part of a pose that is not a contact
grasp (the jaw axis missing the circle, or ``x_e`` not orthogonal to the wire) is discarded.
Angles are wrapped into the 2-pi window centred on the feasible box so that a feasible pose maps
back exactly.

Engineering defaults of the box (see :class:`GraspBox`)
-------------------------------------------------------
* ``d`` in [2, 9] mm: inside the 10.2 mm jaw of the large needle driver, clear of the clevis.
* ``phi`` in [15, 60] deg: the jaw axis is at least 30 deg away from the needle plane, so the jaw
  crosses the plane only at the clamp and the wire meets the jaw at no less than 30 deg; the lower
  bound keeps ``theta`` well defined (at ``phi = 0`` it is not). The box is not wholly a stable
  grasp of the 5.4 mm needle in the large needle driver: in 22.5 % of it (none below 35 deg of
  ``phi``; 11 % at 35-45, 39 % at 45-52, 47 % at 52-60 deg) the wire more than 1.5 mm of arc from
  the clamp lies between the fingers where they close on the clamp, so that they would rest on
  it there instead. The reset skips those states (``SceneLayout.psm1_clamp_clearance``), so its
  grasps are uniform on the rest of G; the trackers' prior is the whole box, as in the paper.
* ``theta`` in [90, 270] deg: the end-effector sits on the side of the grasped point away from the
  needle's open side (the needle occupies x <= 0), and the interval does not wrap around 2 pi.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

TWO_PI = 2.0 * np.pi
DEFAULT_NEEDLE_RADIUS = 5.4e-3
"""Needle radius of the paper's simulation (m). The paper's real needles are 7 mm and 11.5 mm."""

TAIL_ANGLE = 1.5 * np.pi
TIP_ANGLE = 0.5 * np.pi

WIRE_RADIUS = 0.2e-3
"""Radius (m) of the needle's wire (its cross-section), the default of the environment."""
GRASP_DEPTH = 6.0e-3
"""Distance (m) from the jaw pivot of the point of the jaw that grasps: PSM2's planned grasps
use ``d = GRASP_DEPTH`` (inside G's ``d`` range) and ``achieved_goal`` is that point. Past the
middle of the 10.2 mm jaw, toward its distal third where a needle driver holds a needle: with an
estimate that is off along the approach, a wire nearer than estimated then still sits between the
fingers instead of being driven into the jaw's crotch (a collision), and one farther is still
caught before the tips. Chosen on seeds 500..619 (scripted planner, cPFrp, sigma_n = 1, 3, 5 px,
180 episodes per row and seed block), against the 5 mm of before: raw EE detections at
2 mm / 10 deg 121 -> 133 (seeds 500..559; 6.5 mm 138, 7 mm 139, 7.5 mm 131, 8 mm 125) and
125 -> 140 (560..619), at 1 mm / 5 deg 164 -> 169; with the kinematic EE filter at
2 mm / 10 deg 160 -> 161 (7 mm lost there: misses grow as the grasp point nears the tips),
without EE noise 172 -> 173. The trade: fewer collisions on the last leg, a few more misses.
A deeper grasp only where the estimate is least sure (raw EE detections with EE noise) was
checked on seeds 680..739 (scripted planner, 1 / 3 / 5 px, 180 episodes per row, this constant
set to 6.5 and 7 mm): cPFrp 168 / 169 / 170 of 180 at 1 mm / 5 deg and 141 / 139 / 136 at
2 mm / 10 deg for 6 / 6.5 / 7 mm (unreachable 7 -> 12, 13 there), PF 91 / 97 / 95 and
63 / 69 / 71, the oracle 60 of 60 in each row (59 at 7 mm, 2 mm / 10 deg): no gain for cPFrp,
so one depth stays."""
SCENE_GRASP_DEPTH = 5.0e-3
"""Depth (m) of the PSM2 grasp a reset scene must admit (:class:`regrasp_env.task.SceneSampler`:
some PSM2 grasp at the goal at this depth is reachable and clear), which defines the task's
scenes; the grasp depth the scenes were defined with, kept when :data:`GRASP_DEPTH` moved so
that every seed still starts the same scene."""


# --------------------------------------------------------------------------------------------
# small validated helpers
# --------------------------------------------------------------------------------------------
def _as_float_array(x, name: str, last_dim: int | None = None) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if last_dim is not None and (arr.ndim == 0 or arr.shape[-1] != last_dim):
        raise ValueError(f"{name} must have shape (..., {last_dim}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _as_transform(H, name: str) -> np.ndarray:
    arr = np.asarray(H, dtype=float)
    if arr.ndim < 2 or arr.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _check_radius(radius: float) -> float:
    radius = float(radius)
    if not np.isfinite(radius) or radius <= 0.0:
        raise ValueError(f"needle radius must be a positive finite number (m), got {radius}")
    return radius


def wrap_to_window(angle, center):
    """Wrap ``angle`` into ``[center - pi, center + pi)``."""
    return (np.asarray(angle) - center + np.pi) % TWO_PI + center - np.pi


# --------------------------------------------------------------------------------------------
# needle model
# --------------------------------------------------------------------------------------------
def needle_points(g, radius: float = DEFAULT_NEEDLE_RADIUS) -> np.ndarray:
    """Points ``p(g) = r [cos g, sin g, 0]`` in {n}; shape ``g.shape + (3,)``."""
    radius = _check_radius(radius)
    g = np.asarray(g, dtype=float)
    return np.stack([radius * np.cos(g), radius * np.sin(g), np.zeros_like(g)], axis=-1)


def needle_tangents(g) -> np.ndarray:
    """Unit tangents ``t(g) = [-sin g, cos g, 0]`` in {n} (tail to tip direction)."""
    g = np.asarray(g, dtype=float)
    return np.stack([-np.sin(g), np.cos(g), np.zeros_like(g)], axis=-1)


def keypoint_angles(n: int = 5) -> np.ndarray:
    """``n`` evenly spaced needle angles from tail (3pi/2) to tip (pi/2): the keypoints."""
    if int(n) < 2:
        raise ValueError(f"need at least 2 keypoints (tail and tip), got {n}")
    return np.linspace(TAIL_ANGLE, TIP_ANGLE, int(n))


@dataclass(frozen=True)
class Needle:
    """A semicircular suture needle of radius ``radius`` (m) in its own frame {n}."""

    radius: float = DEFAULT_NEEDLE_RADIUS

    def __post_init__(self) -> None:
        _check_radius(self.radius)

    def points(self, g) -> np.ndarray:
        return needle_points(g, self.radius)

    def tangents(self, g) -> np.ndarray:
        return needle_tangents(g)

    @property
    def tail(self) -> np.ndarray:
        return needle_points(TAIL_ANGLE, self.radius)

    @property
    def tip(self) -> np.ndarray:
        return needle_points(TIP_ANGLE, self.radius)

    def keypoints(self, n: int = 5) -> np.ndarray:
        """The ``n`` keypoints from tail to tip, shape ``(n, 3)``."""
        return needle_points(keypoint_angles(n), self.radius)

    @property
    def arc_length(self) -> float:
        return float(np.pi * self.radius)


# --------------------------------------------------------------------------------------------
# feasible box G
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GraspBox:
    """Bounds of the feasible grasp set G in intermediate parameters (SI units).

    The reparameterized box is ``[s_min, s_max]`` with ``s = (alpha, w, u, v)``. Defaults are the
    project's engineering choices documented in the module docstring.
    """

    alpha_min: float = 0.5 * np.pi
    alpha_max: float = 1.5 * np.pi
    d_min: float = 2.0e-3
    d_max: float = 9.0e-3
    theta_min: float = 0.5 * np.pi
    theta_max: float = 1.5 * np.pi
    phi_min: float = np.deg2rad(15.0)
    phi_max: float = np.deg2rad(60.0)
    s_min: np.ndarray = field(init=False, repr=False, compare=False)
    s_max: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("alpha_min", "alpha_max", "d_min", "d_max", "theta_min", "theta_max",
                     "phi_min", "phi_max"):
            value = getattr(self, name)
            if not np.isfinite(value):
                raise ValueError(f"GraspBox.{name} must be finite, got {value}")
        pairs = (("alpha", 0.0, TWO_PI), ("d", 0.0, np.inf), ("theta", -np.inf, np.inf),
                 ("phi", 0.0, np.pi))
        for name, lo_lim, hi_lim in pairs:
            lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if not lo < hi:
                raise ValueError(f"GraspBox.{name}_min must be < {name}_max, got {lo} >= {hi}")
            if lo < lo_lim or hi > hi_lim:
                raise ValueError(
                    f"GraspBox {name} bounds [{lo}, {hi}] outside [{lo_lim}, {hi_lim}]")
        if self.d_min <= 0.0:
            raise ValueError(f"GraspBox.d_min must be > 0, got {self.d_min}")
        if self.theta_max - self.theta_min >= TWO_PI:
            raise ValueError("GraspBox theta range must be shorter than 2 pi (no wrap-around)")
        s_min = np.array([self.alpha_min, self.d_min**3, self.theta_min / TWO_PI,
                          0.5 * (np.cos(self.phi_max) + 1.0)])
        s_max = np.array([self.alpha_max, self.d_max**3, self.theta_max / TWO_PI,
                          0.5 * (np.cos(self.phi_min) + 1.0)])
        s_min.setflags(write=False)
        s_max.setflags(write=False)
        object.__setattr__(self, "s_min", s_min)
        object.__setattr__(self, "s_max", s_max)

    @property
    def s_range(self) -> np.ndarray:
        return self.s_max - self.s_min

    @property
    def alpha_center(self) -> float:
        return 0.5 * (self.alpha_min + self.alpha_max)

    @property
    def theta_center(self) -> float:
        return 0.5 * (self.theta_min + self.theta_max)

    def sample(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        """Uniform samples in G (paper Eqs. (15)-(19)); shape ``(4,)`` or ``(n, 4)``."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError("rng must be a numpy.random.Generator")
        size = (4,) if n is None else (int(n), 4)
        return rng.uniform(self.s_min, self.s_max, size=size)

    def clip(self, s) -> np.ndarray:
        s = _as_float_array(s, "state", 4)
        return np.clip(s, self.s_min, self.s_max)

    def contains(self, s, atol: float = 1e-12) -> np.ndarray:
        """Membership test; NaN states are not members. Shape ``s.shape[:-1]``."""
        s = np.asarray(s, dtype=float)
        if s.ndim == 0 or s.shape[-1] != 4:
            raise ValueError(f"state must have shape (..., 4), got {s.shape}")
        tol = atol * np.maximum(1.0, np.abs(self.s_max))
        return np.all((s >= self.s_min - tol) & (s <= self.s_max + tol), axis=-1)

    def normalize(self, s) -> np.ndarray:
        """Map G to the unit hypercube (for kernels and spreads)."""
        return (np.asarray(s, dtype=float) - self.s_min) / self.s_range

    @property
    def centre(self) -> np.ndarray:
        """The state at the centre of the box, ``(s_min + s_max) / 2``."""
        return 0.5 * (self.s_min + self.s_max)

    def centre_needle_pose(self, radius: float) -> np.ndarray:
        """``H_e_n`` of the grasp at the centre of G: the prior needle pose relative to the
        holding end-effector when nothing better is known."""
        return invert_transform(state_to_pose(self.centre, radius))

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in (
            "alpha_min", "alpha_max", "d_min", "d_max", "theta_min", "theta_max",
            "phi_min", "phi_max")}


DEFAULT_BOX = GraspBox()


# --------------------------------------------------------------------------------------------
# (alpha, d, theta, phi) <-> (alpha, w, u, v)
# --------------------------------------------------------------------------------------------
def params_to_state(params) -> np.ndarray:
    """``(alpha, d, theta, phi) -> (alpha, w, u, v)`` (paper Eq. (5))."""
    p = _as_float_array(params, "params", 4)
    alpha, d, theta, phi = np.moveaxis(p, -1, 0)
    if np.any(d < 0.0):
        raise ValueError("grasp distance d must be >= 0")
    return np.stack([alpha, d**3, theta / TWO_PI, 0.5 * (np.cos(phi) + 1.0)], axis=-1)


def state_to_params(state) -> np.ndarray:
    """``(alpha, w, u, v) -> (alpha, d, theta, phi)``, the inverse of Eq. (5)."""
    s = _as_float_array(state, "state", 4)
    alpha, w, u, v = np.moveaxis(s, -1, 0)
    if np.any(w < 0.0):
        raise ValueError("state w = d^3 must be >= 0")
    if np.any((v < -1e-12) | (v > 1.0 + 1e-12)):
        raise ValueError("state v = (cos phi + 1)/2 must lie in [0, 1]")
    phi = np.arccos(np.clip(2.0 * v - 1.0, -1.0, 1.0))
    return np.stack([alpha, np.cbrt(w), TWO_PI * u, phi], axis=-1)


# --------------------------------------------------------------------------------------------
# state -> pose
# --------------------------------------------------------------------------------------------
def params_to_pose(params, radius: float = DEFAULT_NEEDLE_RADIUS) -> np.ndarray:
    """End-effector pose in the needle frame, ``H_n_e``, from ``(alpha, d, theta, phi)``.

    Shape ``params.shape[:-1] + (4, 4)``.
    """
    radius = _check_radius(radius)
    p = _as_float_array(params, "params", 4)
    alpha, d, theta, phi = np.moveaxis(p, -1, 0)
    if np.any(d <= 0.0):
        raise ValueError("grasp distance d must be > 0")
    g = needle_points(alpha, radius)
    t = needle_tangents(alpha)
    direction = np.stack([np.sin(phi) * np.cos(theta), np.sin(phi) * np.sin(theta), np.cos(phi)],
                         axis=-1)
    b_e = g + d[..., None] * direction
    y_e = -direction
    x_e = np.cross(y_e, t)
    norm = np.linalg.norm(x_e, axis=-1, keepdims=True)
    if np.any(norm < 1e-9):
        raise ValueError("jaw axis is parallel to the needle tangent: the grasp is degenerate")
    x_e = x_e / norm
    z_e = np.cross(x_e, y_e)
    H = np.zeros(p.shape[:-1] + (4, 4))
    H[..., :3, 0] = x_e
    H[..., :3, 1] = y_e
    H[..., :3, 2] = z_e
    H[..., :3, 3] = b_e
    H[..., 3, 3] = 1.0
    return H


def state_to_pose(state, radius: float = DEFAULT_NEEDLE_RADIUS) -> np.ndarray:
    """``H_n_e`` from the reparameterized state ``(alpha, w, u, v)``."""
    return params_to_pose(state_to_params(state), radius)


# --------------------------------------------------------------------------------------------
# pose -> state (projection)
# --------------------------------------------------------------------------------------------
def pose_to_params(H_n_e, box: GraspBox = DEFAULT_BOX, parallel_tol: float = 1e-9) -> np.ndarray:
    """Project an end-effector pose in the needle frame to ``(alpha, d, theta, phi)``.

    The grasped point is where the ``y_e`` axis meets the needle plane (paper Eq. (10)). Angles are
    wrapped into the 2-pi windows centred on ``box``. If the needle plane lies behind the jaw pivot
    (``beta < 0``) the result describes the mirrored approach; no pose is rejected except those
    whose jaw axis is parallel to the needle plane, which have no intersection (``ValueError``).
    """
    H = _as_transform(H_n_e, "H_n_e")
    b_e = H[..., :3, 3]
    y_e = H[..., :3, 1]
    yz = y_e[..., 2]
    if np.any(np.abs(yz) < parallel_tol):
        raise ValueError("the end-effector y axis is parallel to the needle plane: "
                         "no grasped point (pose_to_state is undefined)")
    beta = -b_e[..., 2] / yz
    b_g = b_e + beta[..., None] * y_e
    alpha = wrap_to_window(np.arctan2(b_g[..., 1], b_g[..., 0]), box.alpha_center)
    rel = b_e - b_g
    d = np.linalg.norm(rel, axis=-1)
    if np.any(d <= 0.0):
        raise ValueError("the jaw pivot lies in the needle plane (d = 0): grasp undefined")
    theta = wrap_to_window(np.arctan2(rel[..., 1], rel[..., 0]), box.theta_center)
    phi = np.arccos(np.clip(rel[..., 2] / d, -1.0, 1.0))
    return np.stack([alpha, d, theta, phi], axis=-1)


def pose_to_state(H_n_e, box: GraspBox = DEFAULT_BOX, parallel_tol: float = 1e-9) -> np.ndarray:
    """Project ``H_n_e`` to the reparameterized state ``(alpha, w, u, v)`` (not clipped to G)."""
    return params_to_state(pose_to_params(H_n_e, box, parallel_tol))


# --------------------------------------------------------------------------------------------
# rigid transforms
# --------------------------------------------------------------------------------------------
def invert_transform(H) -> np.ndarray:
    """Inverse of (batched) homogeneous transforms, using ``R^T``."""
    H = np.asarray(H, dtype=float)
    R = H[..., :3, :3]
    t = H[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(H)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def make_transform(R=None, t=None) -> np.ndarray:
    """Homogeneous transform(s) from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    R = np.eye(3) if R is None else np.asarray(R, dtype=float)
    t = np.zeros(3) if t is None else np.asarray(t, dtype=float)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    H = np.zeros(batch + (4, 4))
    H[..., :3, :3] = R
    H[..., :3, 3] = t
    H[..., 3, 3] = 1.0
    return H


def needle_pose_in_camera(H_c_e, H_n_e) -> np.ndarray:
    """Needle pose in the camera frame from a camera-frame EE pose and the grasp pose:
    ``H_c_n = H_c_e (H_n_e)^-1`` (paper Eq. (9) rearranged)."""
    H_c_e = _as_transform(H_c_e, "H_c_e")
    H_n_e = _as_transform(H_n_e, "H_n_e")
    return H_c_e @ invert_transform(H_n_e)


def state_to_camera_pose(state, H_c_e, radius: float = DEFAULT_NEEDLE_RADIUS) -> np.ndarray:
    """Needle pose ``H_c_n`` in the camera frame for grasp state(s) and an EE pose ``H_c_e``."""
    return needle_pose_in_camera(H_c_e, state_to_pose(state, radius))


def camera_pose_to_state(H_c_n, H_c_e, box: GraspBox = DEFAULT_BOX) -> np.ndarray:
    """Grasp state of a camera-frame needle pose held by an EE at ``H_c_e`` (paper Eq. (9)):
    ``H_n_e = (H_c_n)^-1 H_c_e``, then :func:`pose_to_state`."""
    H_c_n = _as_transform(H_c_n, "H_c_n")
    H_c_e = _as_transform(H_c_e, "H_c_e")
    return pose_to_state(invert_transform(H_c_n) @ H_c_e, box)


def rotation_angle(R_a, R_b) -> np.ndarray:
    """Geodesic angle (rad) between rotation matrices, batched: ``|log(R_a R_b^T)|``, which is the
    paper's orientation error ``||q_t q_bar_t^-1||`` for axis-angle vectors."""
    R = np.asarray(R_a, dtype=float) @ np.swapaxes(np.asarray(R_b, dtype=float), -1, -2)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    sin = 0.5 * np.linalg.norm(skew, axis=-1)
    return np.arctan2(sin, cos)  # accurate near 0 and pi, unlike arccos alone


def log_so3(R) -> np.ndarray:
    """Rotation vector (axis times angle, rad, angle in [0, pi]) of one rotation matrix
    ``(3, 3)``: through the unit quaternion (Shepperd's choice of the largest component, so it
    is accurate at every angle, 0 and pi included), as ``scipy``'s ``Rotation.from_matrix(R)
    .as_rotvec()`` but for one matrix at a tenth of the cost (the planner's servo paths call it
    thousands of times per plan). ``R`` is taken to be a rotation (not re-orthogonalised)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R, dtype=float).tolist()
    tr = r00 + r11 + r22
    k = max(range(4), key=(tr, r00, r11, r22).__getitem__)
    if k == 0:
        w, x, y, z = 1.0 + tr, r21 - r12, r02 - r20, r10 - r01
    elif k == 1:
        w, x, y, z = r21 - r12, 1.0 + 2.0 * r00 - tr, r01 + r10, r02 + r20
    elif k == 2:
        w, x, y, z = r02 - r20, r01 + r10, 1.0 + 2.0 * r11 - tr, r12 + r21
    else:
        w, x, y, z = r10 - r01, r02 + r20, r12 + r21, 1.0 + 2.0 * r22 - tr
    if w < 0.0:                           # the quaternion with w >= 0: angle in [0, pi]
        w, x, y, z = -w, -x, -y, -z
    v = math.sqrt(x * x + y * y + z * z)             # |vector part|, unnormalised
    scale = 2.0 * math.atan2(v, w) / v if v > 0.0 else 0.0   # angle / |vector part|
    return np.array([scale * x, scale * y, scale * z])


def exp_so3(rotvec) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` of one rotation vector (Rodrigues' formula, its series at small
    angles): the inverse of :func:`log_so3`, as ``scipy``'s ``Rotation.from_rotvec(v)
    .as_matrix()``."""
    x, y, z = (float(c) for c in rotvec)
    th2 = x * x + y * y + z * z
    if th2 < 1e-12:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return np.array([[1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
                     [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
                     [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)]])


def project_to_so3(M) -> np.ndarray:
    """Nearest rotation(s) in the Frobenius norm to 3x3 matrices ``(..., 3, 3)`` (SVD with the
    determinant correction): the chordal mean of rotations is ``project_to_so3(mean(R_i))``."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[..., :, 2] *= np.where(d == 0.0, 1.0, d)[..., None]
    return U @ Vt


def rot_y(angle) -> np.ndarray:
    """Rotation matrices about the y axis, shape ``angle.shape + (3, 3)``."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0] = c
    R[..., 0, 2] = s
    R[..., 1, 1] = 1.0
    R[..., 2, 0] = -s
    R[..., 2, 2] = c
    return R
