"""Rendering (render_mode="rgb_array") and rendered keypoints (keypoints="rendered")."""

import hashlib
import json
import math
import warnings

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env

import regrasp_env  # noqa: F401  (registers the env)
from regrasp_env import actions as act
from regrasp_env import geometry as geo
from regrasp_env import observation as ob
from regrasp_env import render as rd
from regrasp_env.camera import StereoCamera
from regrasp_env.env import NeedleRegraspEnv
from regrasp_env.sim import Sim

# ------------------------------------------------------------------ default mode unchanged
# (When rendering was added, the default rollout's digest was checked against one recorded
# before the change; a hard-coded digest would tie the test to one machine's float results, so
# the test compares the default against the same rollout with rendering switched on.)

KW = dict(tracker="oracle", keypoint_noise_px=2.0, ee_pos_noise_m=1e-3, ee_rot_noise_rad=0.05)


def _default_env(**extra):
    return NeedleRegraspEnv(**KW, **extra)


def _rollout_digest(env, seed=11, n=30, render=False):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(99)
    parts = [obs["observation"], obs["achieved_goal"], obs["desired_goal"]]
    for _ in range(n):
        a = rng.uniform(-1, 1, act.ACTION_SIZE)
        a[act.jaw(act.PSM1)] = act.CLOSE
        obs, r, term, trunc, _ = env.step(a)
        if render:
            env.render()
        parts += [obs["observation"], obs["achieved_goal"], obs["desired_goal"],
                  np.float32([r])]
        if term or trunc:
            obs, _ = env.reset()
            parts.append(obs["observation"])
    parts.append(env.np_random.random(4).astype(np.float32))
    data = np.concatenate([np.ravel(p).astype(np.float32) for p in parts])
    return hashlib.sha256(data.tobytes()).hexdigest()


def test_default_mode_unchanged_by_rendering():
    reference = _rollout_digest(_default_env())
    # naming the default explicitly, and rendering between steps, changes nothing
    env = _default_env(keypoints="projected", render_mode="rgb_array", render_overlay="all")
    assert _rollout_digest(env, render=True) == reference
    env.close()
    # and the digest is sensitive: another seed gives another rollout
    assert _rollout_digest(_default_env(), seed=12) != reference


@pytest.mark.parametrize("kw, field", [
    (dict(keypoints="segmented"), "keypoints"),
    (dict(keypoints=None), "keypoints"),
    (dict(render_overlay="stars"), "render_overlay"),
    (dict(render_overlay=3), "render_overlay"),
    (dict(render_mode="human"), "render_mode"),
])
def test_new_kwargs_validated(kw, field):
    with pytest.raises(ValueError, match=field):
        NeedleRegraspEnv(**kw)


# ---------------------------------------------------------------------------- matrices
@pytest.mark.parametrize("camera", [StereoCamera(), StereoCamera(cx=101.0, cy=150.5,
                                                                focal_px=400.0)])
def test_gl_projection_reproduces_pinhole(camera):
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-0.02, 0.02, 50), rng.uniform(-0.02, 0.02, 50),
                         rng.uniform(0.05, 0.2, 50)])
    P = rd.gl_projection_matrix(camera, shift=(0.0, 0.0))
    for i in range(2):
        V = rd.gl_view_matrix(camera, i)
        clip = (P @ V @ np.column_stack([X, np.ones(len(X))]).T).T
        ndc = clip[:, :3] / clip[:, 3:]
        u = (ndc[:, 0] + 1.0) * 0.5 * camera.width
        v = (1.0 - ndc[:, 1]) * 0.5 * camera.height
        np.testing.assert_allclose(np.column_stack([u, v]), camera.project(X)[:, i],
                                   atol=1e-9)
        assert np.all(np.abs(ndc[:, 2]) < 1.0)  # inside the depth range
    assert len(rd.gl_list(P)) == 16 and rd.gl_list(P)[11] == -1.0  # column-major


@pytest.mark.parametrize("camera", [StereoCamera(), StereoCamera(cx=110.0, cy=150.0)])
def test_rendered_sphere_lands_on_analytic_projection(camera):
    """A 1 mm sphere's mask centroid (pixel centres at i + 0.5) vs its projected centre."""
    sim = Sim()
    c = sim.client
    vs = c.createVisualShape(p.GEOM_SPHERE, radius=1.0e-3, rgbaColor=[1, 0, 0, 1])
    body = c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=vs)
    P = rd.gl_list(rd.gl_projection_matrix(camera))
    rng = np.random.default_rng(1)
    errs = []
    for _ in range(12):
        X = np.array([rng.uniform(-0.012, 0.012), rng.uniform(-0.012, 0.012),
                      rng.uniform(0.08, 0.12)])
        c.resetBasePositionAndOrientation(body, X.tolist(), [0, 0, 0, 1])
        for i in range(2):
            _, buf, seg = sim.render(rd.gl_list(rd.gl_view_matrix(camera, i)), P,
                                     camera.width, camera.height)
            rows, cols = np.nonzero(seg == body)
            centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5])
            errs.append(centroid - camera.project(X)[i])
            # depth buffer -> metric depth at the sphere's front
            z = rd.linear_depth(buf[rows, cols], camera.near).min()
            assert z == pytest.approx(X[2] - 1.0e-3, abs=2e-4)
    sim.close()
    errs = np.array(errs)
    assert np.abs(errs).max() < 0.35, errs
    assert np.all(np.abs(errs.mean(axis=0)) < 0.08), errs.mean(axis=0)


# ----------------------------------------------------------------------------- render()
def test_render_shape_dtype_and_overlay():
    env = NeedleRegraspEnv(render_mode="rgb_array", tracker="oracle")
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (256, 512, 3) and img.dtype == np.uint8
    left, right = img[:, :256], img[:, 256:]
    assert not np.array_equal(left, right)  # stereo: disparity
    plain = img.copy()
    env.close()
    for layer in rd.OVERLAY_LAYERS:
        env = NeedleRegraspEnv(render_mode="rgb_array", tracker="oracle", render_overlay=layer)
        env.reset(seed=0)
        over = env.render()
        env.close()
        assert over.shape == plain.shape and over.dtype == np.uint8
        changed = np.any(over != plain, axis=-1)
        for side in (changed[:, :256], changed[:, 256:]):
            assert side.sum() > 20, layer
        # the changed pixels carry the layer's colour (antialiased: the closest of the three)
        mean = over[changed].astype(float).mean(axis=0)
        dist = {k: np.linalg.norm(mean - np.array(c)) for k, c in rd.COLORS.items()}
        assert min(dist, key=dist.get) == layer, (layer, mean)


def test_render_before_reset_is_one_line_naming_reset():
    """The environment class itself (gym.make's order check aside) drew the scene it was built
    with, a needle no episode had; it now asks for reset() as step() does."""
    from regrasp_env.env import NeedleRegraspEnv

    env = NeedleRegraspEnv(render_mode="rgb_array")
    try:
        with pytest.raises(RuntimeError, match=r"call reset\(\) before render\(\)"):
            env.render()
        env.reset(seed=0)
        assert env.render().shape == (256, 512, 3)
    finally:
        env.close()


def test_render_without_render_mode_returns_none():
    env = NeedleRegraspEnv()
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert env.render() is None
    assert "rgb_array" in NeedleRegraspEnv.metadata["render_modes"]


def test_check_env_rendered_mode():
    env = NeedleRegraspEnv(render_mode="rgb_array", keypoints="rendered", tracker="oracle")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env)
    env.close()


# ------------------------------------------------------------------- rendered keypoints
def _hide_psms(env):
    far = np.eye(4)
    far[:3, 3] = [0.0, 0.0, -1.0]  # behind the camera; env.sim re-syncs joints, not bases
    for name in ("psm1", "psm2"):
        env.sim.set_pose(name, far)


def _analytic(env, H_c_n=None):
    return env.sensor.project(env.H_c_n if H_c_n is None else H_c_n)


def _rendered(env, H_c_n=None):
    H = env.H_c_n if H_c_n is None else H_c_n
    return env.scene.rendered_keypoints(H, env.sensor.keypoint_angles)


RENDERED_TOL_MEDIAN_PX = 0.3
RENDERED_TOL_MAX_PX = 1.0


@pytest.mark.slow
def test_rendered_keypoints_match_analytic_without_occluders():
    env = NeedleRegraspEnv(keypoints="rendered")
    errs = []
    for seed in range(24):
        env.reset(seed=seed)
        _hide_psms(env)
        uv, vis = _rendered(env)
        ref, ref_vis = _analytic(env)
        assert ref_vis.all() and vis.all(), (seed, vis)
        errs.append(np.linalg.norm(uv - ref, axis=-1).ravel())
    errs = np.concatenate(errs)
    print(f"rendered vs analytic keypoints, {errs.size} points: median {np.median(errs):.3f} px, "
          f"max {errs.max():.3f} px")
    assert np.median(errs) < RENDERED_TOL_MEDIAN_PX
    assert errs.max() < RENDERED_TOL_MAX_PX
    env.close()


def test_rendered_keypoints_with_tools_in_view():
    """The arms hide parts of the needle: hidden points are flagged; the seen ones are right."""
    env = NeedleRegraspEnv(keypoints="rendered")
    errs, n_vis, n_all = [], 0, 0
    for seed in range(12):
        obs, _ = env.reset(seed=seed)
        f = env.measurement
        ref, ref_vis = _analytic(env)
        assert not np.any(f.visible & ~ref_vis)  # never visible where the analytic isn't
        assert np.all(np.isnan(f.keypoints[~f.visible]))
        assert np.all(np.isfinite(f.keypoints[f.visible]))
        o = ob.decode(obs["observation"])
        np.testing.assert_array_equal(o["visible"], f.visible.ravel().astype(np.float32))
        assert np.all(np.isfinite(obs["observation"]))
        assert env.observation_space.contains(obs)
        errs.append(np.linalg.norm(f.keypoints - ref, axis=-1)[f.visible])
        n_vis += int(f.visible.sum())
        n_all += f.visible.size
    errs = np.concatenate(errs)
    assert n_vis > 0.4 * n_all
    assert errs.max() < RENDERED_TOL_MAX_PX
    env.close()


def test_rendered_mode_same_noise_stream_and_deterministic():
    """Rendered keypoints get the same pixel noise from the same generator as projected ones."""
    def run(mode):
        env = NeedleRegraspEnv(keypoints=mode, keypoint_noise_px=1.5, ee_pos_noise_m=1e-3)
        env.reset(seed=4)
        a = act.make(motion1=[0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
        frames = [env.measurement]
        for _ in range(3):
            env.step(a)
            frames.append(env.measurement)
        state = env.np_random.bit_generator.state
        env.close()
        return frames, state

    proj, s1 = run("projected")
    rend, s2 = run("rendered")
    rend2, _ = run("rendered")
    assert s1 == s2  # same number of draws
    for fp, fr, fr2 in zip(proj, rend, rend2, strict=True):
        np.testing.assert_array_equal(fp.ee_poses, fr.ee_poses)
        np.testing.assert_array_equal(fr.keypoints, fr2.keypoints)
        both = fp.visible & fr.visible
        # same noise sample on both: the difference is the rendering error only
        assert np.abs(fp.keypoints - fr.keypoints)[both].max() < RENDERED_TOL_MAX_PX


def test_needle_out_of_view_gives_all_invisible():
    env = NeedleRegraspEnv(keypoints="rendered", tracker="oracle")
    env.reset(seed=0)
    for shift in ([0.2, 0.0, 0.0], [0.0, 0.0, -0.2]):  # far to the side, behind the camera
        H = env.H_c_n.copy()
        H[:3, 3] += shift
        frame = env.sensor.sense(env.psms, H, 0, env.np_random)
        assert not frame.visible.any()
        assert np.all(np.isnan(frame.keypoints))
        jaws = np.array([p.jaw for p in env.psms])
        obs = ob.assemble(np.stack([p.q for p in env.psms]), jaws, jaws,
                          frame, None, env.box.centre_needle_pose(env.needle_radius),
                          math.pi, env.needle_radius, (env.camera.width, env.camera.height),
                          handover=False)
        assert np.all(obs["observation"][ob.LAYOUT["visible"]] == 0)
        assert np.all(obs["observation"][ob.LAYOUT["keypoints"]] == 0)
        assert np.all(np.isfinite(obs["observation"]))
    env.close()


def test_needle_leaving_the_image_flags_the_points_outside():
    env = NeedleRegraspEnv(keypoints="rendered")
    env.reset(seed=1)
    _hide_psms(env)
    ref, _ = _analytic(env)
    # move the needle left until its centre column sits on the left image border
    H = env.H_c_n.copy()
    H[0, 3] -= ref[0, :, 0].mean() / env.camera.focal_px * H[2, 3]
    uv, vis = _rendered(env, H)
    ref, ref_vis = _analytic(env, H)
    assert ref_vis[0].any() and not ref_vis[0].all()
    assert not np.any(vis & ~ref_vis)
    inside = ref_vis & (ref[..., 0] > 3.0)  # well inside the image: found
    assert np.all(vis[inside])
    env.close()


def _occluding_psm2_pose(env, point_c, tangent_c, gap=4.0e-3):
    """A PSM2 pose whose closed jaw hides ``point_c`` from both cameras, ``gap`` in front of it."""
    psm2 = env.psms[1]
    ray = point_c - 0.5 * env.camera.offsets[1]
    ray /= np.linalg.norm(ray)
    across = np.cross(ray, tangent_c)
    across /= np.linalg.norm(across)
    centre = point_c - gap * ray  # where the middle of the jaw goes
    for sign_x in (1.0, -1.0):
        for ang in np.linspace(0.0, 2 * math.pi, 12, endpoint=False):
            x = sign_x * ray
            y = math.cos(ang) * across + math.sin(ang) * np.cross(x, across)
            # keep the jaw roughly across the wire
            if abs(y @ tangent_c) > 0.5:
                continue
            R = np.column_stack([x, y, np.cross(x, y)])
            H = geo.make_transform(R, centre - 5.0e-3 * y)
            res = psm2.solve(H)
            if res.success:
                return res.q
    return None


def test_jaw_over_the_needle_hides_points_and_tracker_keeps_working():
    env = gym.make("NeedleRegrasp-v0", tracker="cpfrp", keypoints="rendered", info_level="full",
                   tracker_overrides={"n_particles": 500})
    base = env.unwrapped
    target = 2  # the middle keypoint (g = pi)
    for seed in range(20):
        env.reset(seed=seed)
        if base.measurement.visible[:, target].all():
            break
    else:
        pytest.skip("no scene with the middle keypoint visible")
    g = base.sensor.keypoint_angles[target]
    R, t = base.H_c_n[:3, :3], base.H_c_n[:3, 3]
    point = R @ geo.needle_points(g, base.needle_radius) + t
    tangent = R @ geo.needle_tangents(g)
    q = _occluding_psm2_pose(base, point, tangent)
    assert q is not None, "no reachable occluding pose for PSM2"
    base.psms[1].set_state(q, 0.0)
    a = act.make(jaw1=act.CLOSE, jaw2=act.CLOSE)  # both jaws stay closed; nothing moves
    for _ in range(3):
        obs, _, term, _, info = env.step(a)
        assert not term, info["failure_reason"]
        frame = base.measurement
        assert not frame.visible[:, target].any(), frame.visible
        assert frame.visible.sum() >= 2
        o = ob.decode(obs["observation"])
        assert o["visible"].reshape(2, 5)[:, target].sum() == 0
        est = info["estimate"]
        assert np.all(np.isfinite(est.H_c_n)) and np.all(np.isfinite(est.H_e_n))
        assert info["tracking_error"]["pos_m"] < 5e-3
    env.close()


def test_make_with_rendered_keypoints_and_rgb_array():
    env = gym.make("NeedleRegrasp-v0", keypoints="rendered", render_mode="rgb_array",
                   render_overlay=True, tracker="oracle")
    obs, _ = env.reset(seed=3)
    assert env.unwrapped.keypoints_mode == "rendered"
    img = env.render()
    assert img.shape == (256, 512, 3)
    obs, *_ = env.step(np.zeros(act.ACTION_SIZE, dtype=np.float32))
    assert np.all(np.isfinite(obs["observation"]))
    env.close()


@pytest.mark.slow
def test_reconstruct_smoke(tmp_path, capsys):
    from experiments.cli.reconstruct import main

    assert main(["--episodes", "1", "--seed", "0", "--steps", "3", "--n-particles", "200",
                 "--out", str(tmp_path), "--json"]) == 0
    out = capsys.readouterr()
    res = json.loads(out.out)
    assert (tmp_path / "reconstruction.png").stat().st_size > 10_000
    assert set(res["episodes"][0]) == {"seed", "pf", "cpfrp"}
    assert set(res["episodes"][0]["pf"]) == {"steps", "feasible", "rel_pos_mm", "rel_rot_deg"}
    assert "not paired" not in out.err


@pytest.mark.parametrize("argv", [["--needle-radius", "60"], ["--seed", "-1"],
                                  ["--n-particles", "0"]])
def test_reconstruct_bad_input_is_one_line(tmp_path, cli_fails, argv):
    from experiments.cli.reconstruct import main

    cli_fails(main, [*argv, "--out", str(tmp_path / "r")], argv[0])
    assert not (tmp_path / "r").exists()


def test_needle_link_colouring_and_exact_thickness():
    env = NeedleRegraspEnv(render_mode="rgb_array")
    env.reset(seed=2)
    _hide_psms(env)
    sim = env.sim
    n = sim.n_needle_links
    colors = np.zeros((n, 4))
    colors[:, 3] = 1.0
    colors[: n // 2, 0] = 1.0  # tip half red, tail half blue
    colors[n // 2:, 2] = 1.0
    sim.set_color("needle", colors, links=range(n))
    views, proj = env.scene.gl_matrices()
    rgb, buf, seg = sim.render(views[0], proj, 256, 256)
    body, link = rd.decode_segmentation(seg)
    needle = body == sim.bodies["needle"]
    red = needle & (link < n // 2)
    blue = needle & (link >= n // 2)
    assert red.any() and blue.any()
    assert rgb[red][:, 0].mean() > 2 * rgb[red][:, 2].mean()
    assert rgb[blue][:, 2].mean() > 2 * rgb[blue][:, 0].mean()
    # the wire is drawn at its true thickness: area ~ length x 2 r in pixels
    z = env.H_c_n[2, 3]
    length_px = math.pi * env.needle_radius * env.camera.focal_px / z
    width_px = needle.sum() / length_px
    assert 0.6 * 2 * env.wire_radius * env.camera.focal_px / z < width_px
    assert width_px < 1.6 * 2 * env.wire_radius * env.camera.focal_px / z
    env.close()
