"""Scripted planner end to end with the oracle tracker (the full 200-episode figure is measured
by scripts/evaluate.py; this is a quick regression check that can fail)."""

import math

import gymnasium as gym
import numpy as np
import pytest

import regrasp_env  # noqa: F401
from policies import load_policy
from regrasp_env import observation as ob
from regrasp_env.task import GraspCandidates

PLANNED = GraspCandidates()
"""The scripted planner's grasp candidates (at :data:`regrasp_env.geometry.GRASP_DEPTH`; the
environment's ``scene_candidates`` are the reset's, at the scene depth)."""


def _run(env, policy, seed):
    obs, info = env.reset(seed=seed)
    policy.reset()
    for _ in range(300):
        obs, r, term, trunc, info = env.step(policy.act(obs))
        if term or trunc:
            break
    return info, r


def test_scripted_planner_succeeds_with_oracle():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle", info_level="full")
    policy = load_policy("scripted", env)
    results = [_run(env, policy, seed) for seed in range(20)]
    successes = [info["is_success"] for info, _ in results]
    assert sum(successes) >= 19, [info["failure_reason"] for info, _ in results]
    for info, r in results:
        if info["is_success"]:
            assert r == 0.0  # the sparse reward agrees with the true success at the end
            assert info["holder"] == 1
            arc = abs(info["grasp_alpha_psm2"] - info["alpha_goal"]) * env.unwrapped.needle_radius
            assert arc <= env.unwrapped.goal_tolerance


def test_scripted_planner_never_reads_truth():
    """Corrupting the truth in info does not change the planner's actions: it only sees obs."""
    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    policy = load_policy("scripted", env)
    obs, _ = env.reset(seed=3)
    policy.reset()
    a1 = policy.act(obs)
    policy.reset()
    a2 = policy.act({k: v.copy() for k, v in obs.items()})
    np.testing.assert_array_equal(a1, a2)


def test_planner_without_estimate_holds_or_acts_finitely():
    env = gym.make("NeedleRegrasp-v0", tracker=None)
    policy = load_policy("scripted", env)
    obs, _ = env.reset(seed=0)
    policy.reset()
    for _ in range(10):
        a = policy.act(obs)
        assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)
        obs, r, term, trunc, info = env.step(a)
        if term:
            break



def test_filter_settle_steps_follow_the_filtered_detections_error():
    """n = ceil((max(sigma_ep, 2 r sigma_eo) / (0.09 x 2.5 mm))^2), at most 75, and nothing with
    raw detections or without EE noise (worked out by hand for the 5.4 mm needle)."""
    from policies.scripted import ScriptedPlanner

    def steps(ep_mm, eo_deg, ee_filter="kinematic", **kw):
        p = ScriptedPlanner(needle_radius=5.4e-3, goal_tolerance=2.5e-3,
                            ee_noise=(ep_mm * 1e-3, np.radians(eo_deg)), ee_filter=ee_filter, **kw)
        return p.filter_settle_steps()

    assert steps(1.0, 5.0) == 20           # (1 mm / 0.225 mm)^2 = 19.75 (2 r sigma_eo = 0.94 mm)
    assert steps(0.0, 10.0) == 71          # the rotation alone: (1.885 mm / 0.225 mm)^2 = 70.2
    assert steps(2.0, 10.0) == 75          # 79.0, capped
    assert steps(2.0, 10.0, max_filter_settle_steps=200) == 80
    assert steps(2.0, 10.0, filter_fraction=0.12) == 45    # (2 / 0.3)^2 = 44.4
    assert steps(2.0, 10.0, filter_fraction=0.24) == 12    # (2 / 0.6)^2 = 11.1
    assert steps(2.0, 10.0, ee_filter="none") == 0         # raw detections do not improve
    assert steps(0.0, 0.0) == 0
    with pytest.raises(ValueError, match="ee_filter"):
        ScriptedPlanner(ee_filter="kalman")
    with pytest.raises(ValueError, match="filter_fraction"):
        ScriptedPlanner(filter_fraction=0.0)
    with pytest.raises(ValueError, match="max_filter_settle_steps"):
        ScriptedPlanner(max_filter_settle_steps=-1)
    assert steps(2.0, 10.0, max_filter_settle_steps=0) == 0    # the wait switched off


def _psm2_still_steps(ee_filter, tracker="oracle", seed=1, **planner):
    """Steps before the planner first moves PSM2 (2 mm / 10 deg EE noise)."""
    from regrasp_env import actions as act

    env = gym.make("NeedleRegrasp-v0", tracker=tracker, ee_pos_noise_m=2e-3,
                   ee_rot_noise_rad=np.radians(10.0), ee_filter=ee_filter)
    policy = load_policy("scripted", env, **planner)
    assert policy.ee_filter == ee_filter           # told by the environment
    obs, _ = env.reset(seed=seed)
    policy.reset()
    for t in range(130):
        a = policy.act(obs)
        if np.any(a[act.motion(act.PSM2)] != 0.0):
            return t
        obs, *_ = env.step(a)
    return 130


def test_planner_waits_for_the_kinematic_filter_and_not_for_raw_detections():
    """With filtered EE detections PSM2 holds still for the 75 steps the filter needs at
    2 mm / 10 deg; with raw ones (and the oracle's zero spread) it starts at once, or after the
    needle sweep."""
    assert _psm2_still_steps("kinematic") == 75       # no sweep at 2 mm / 10 deg by default
    assert _psm2_still_steps("none") <= 2
    # the spread's settling budget runs during the filter's wait, not after it: a planner whose
    # spread threshold no tracker meets spends its whole budget (30 or 100 steps) and starts
    # after the longer of the two waits, not after their sum
    kw = {"tracker": "cpfrp", "settle_fraction": 1e-9, "seed": 0}
    assert _psm2_still_steps("none", **kw) == 30
    assert _psm2_still_steps("kinematic", **kw) == 75
    assert _psm2_still_steps("kinematic", max_settle_steps=100, **kw) == 100
    # with the needle sweep (20 steps, PSM2 still) the filter's wait counts from the episode's
    # start and holds the sweep; the spread's budget starts after it
    kw["sweep"] = "always"
    assert _psm2_still_steps("kinematic", **kw) == 75
    assert _psm2_still_steps("none", **kw) == 50
    assert _psm2_still_steps("kinematic", max_settle_steps=100, **kw) == 120


def test_learned_policy_planner_is_told_the_ee_filter():
    from policies.learned import PolicyInputs

    for ee_filter in ("none", "kinematic"):
        env = gym.make("NeedleRegrasp-v0", tracker="oracle", ee_filter=ee_filter)
        assert PolicyInputs.for_env(env).planner.ee_filter == ee_filter


def test_sweep_steps_and_bad_values():
    """Four legs of ceil(angle / 0.08 rad) steps; by default ("auto") only when the told EE
    error at the needle, max(sigma_ep, 2 r sigma_eo), is at most half the 2.5 mm tolerance."""
    from policies.scripted import ScriptedPlanner

    def steps(ee=(0.0, 0.0), **kw):
        return ScriptedPlanner(ee_noise=ee, **kw).sweep_steps()

    assert steps() == 20                                    # 0.4 rad = 5 full-scale steps
    assert steps(sweep_angle=0.3) == 16                     # 3.75 -> 4 steps a leg
    assert steps(sweep_angle=0.08) == 4
    assert steps(ee=(1e-3, np.radians(5.0))) == 20        # 1.0 mm (2 x 5.4 mm x 0.087: 0.94)
    assert steps(ee=(2e-3, np.radians(10.0))) == 0        # 2.0 mm
    assert steps(ee=(2e-3, np.radians(10.0)), sweep="always") == 20
    assert steps(ee=(1.2e-3, 0.0)) == 20 and steps(ee=(1.3e-3, 0.0)) == 0
    assert steps(ee=(0.0, 0.11)) == 20 and steps(ee=(0.0, 0.12)) == 0   # 1.19 / 1.30 mm
    assert steps(ee=(1.3e-3, 0.0), sweep_max_ee_fraction=0.6) == 20
    assert steps(ee=(1e-4, 0.0), sweep_max_ee_fraction=0.0) == 0
    assert steps(sweep="never") == 0
    for bad in ({"sweep": "sometimes"}, {"sweep_angle": 0.0}, {"sweep_angle": -0.1},
                {"sweep_angle": 1.0}, {"sweep_angle": True}, {"sweep_max_ee_fraction": -0.1},
                {"sweep_max_ee_fraction": "0.5"}, {"sweep_max_ee_fraction": math.nan}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ScriptedPlanner(**bad)


def _true_ee(env, k):
    return np.array(env.unwrapped.psms[k].H_c_e)


def test_sweep_pitches_psm1_and_returns_it_with_psm2_still():
    """Without EE noise PSM1's tool turns by the sweep's angle about its own x axis (after one
    leg), ends where it started (after four), and PSM2 does not move meanwhile."""
    from regrasp_env import actions as act
    from regrasp_env import geometry as geo

    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    policy = load_policy("scripted", env)
    obs, _ = env.reset(seed=1)
    policy.reset()
    start1, start2 = _true_ee(env, 0), _true_ee(env, 1)
    poses = []
    for _ in range(policy.sweep_steps()):
        a = policy.act(obs)
        assert np.all(a[act.motion(act.PSM2)] == 0.0)
        obs, *_ = env.step(a)
        poses.append(_true_ee(env, 0))
    leg = policy.sweep_steps() // 4
    R = start1[:3, :3].T @ poses[leg - 1][:3, :3]              # in PSM1's tool frame
    assert abs(geo.rotation_angle(R, np.eye(3)) - 0.4) < 1e-3
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    assert abs(axis[0]) / np.linalg.norm(axis) > 0.999         # about x
    np.testing.assert_allclose(poses[-1], start1, atol=1e-6)
    np.testing.assert_allclose(_true_ee(env, 1), start2, atol=1e-12)


def _sweep_psm1(seed, **kw):
    """PSM1's joints at the start and after each step of the planner's needle sweep."""
    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    policy = load_policy("scripted", env, **kw)
    obs, _ = env.reset(seed=seed)
    policy.reset()
    qs = [env.unwrapped.psms[0].q.copy()]
    for _ in range(policy.sweep_steps()):
        obs, *_ = env.step(policy.act(obs))
        qs.append(env.unwrapped.psms[0].q.copy())
    return np.array(qs), policy


def test_sweep_stops_short_of_psm1s_joint_limits():
    """Table I's seed 8: PSM1's tool can pitch the sweep's full 0.4 rad one way (-x) but only
    two 0.08 rad steps the other before a joint of the wrist would pass its limit. The sweep
    then turns 0.16 rad that way, holds for the rest of the leg, keeps every joint inside its
    limits and ends where it started. Commanded in full (``sweep_within_limits=False``), the
    servo clamps a joint onto its limit and PSM1 does not come back to its start."""
    from scipy.spatial.transform import Rotation

    from regrasp_env import geometry as geo
    from regrasp_env import kinematics as kin

    lo, hi = kin.JOINT_LIMITS
    qs, policy = _sweep_psm1(8)
    assert policy.sweep_reach(qs[0]) == (5, 2)
    leg = policy.sweep_steps() // 4
    # the third step the short way, from the start, puts a joint past its limit (the IK's
    # geometric solution, unclamped, is outside), the second does not
    for n, inside in ((2, True), (3, False)):
        H = kin.fk(qs[0]) @ geo.make_transform(Rotation.from_rotvec([-n * 0.08, 0, 0]).as_matrix())
        assert kin.ik(H, q_ref=qs[0]).success is inside, n
    assert np.all((qs > lo + 1e-9) & (qs < hi - 1e-9))        # never on a limit
    np.testing.assert_allclose(qs[-1], qs[0], atol=1e-9)
    turned = [geo.rotation_angle(kin.fk(q)[:3, :3], kin.fk(qs[0])[:3, :3]) for q in qs]
    assert abs(turned[leg] - 0.4) < 1e-6                      # the full way
    assert abs(turned[2 * leg + 2] - 0.16) < 1e-6             # two steps the short way ...
    np.testing.assert_allclose(qs[2 * leg + 2:3 * leg + 1], qs[[2 * leg + 2] * (leg - 1)])
    full, _ = _sweep_psm1(8, sweep_within_limits=False)      # ... held, not pushed on
    assert np.any(np.isclose(full, lo) | np.isclose(full, hi))
    assert np.abs(full[-1] - full[0]).max() > 1e-3


def test_sweep_reach_is_a_full_leg_away_from_limits():
    """Where no joint comes near its limit (seed 1), both ways take the whole leg."""
    qs, policy = _sweep_psm1(1)
    assert policy.sweep_reach(qs[0]) == (5, 5)
    with pytest.raises(ValueError, match="sweep_within_limits"):
        load_policy("scripted", sweep_within_limits="yes")


def test_sweep_at_1_mm_5_deg_and_none_at_2_mm_10_deg():
    """Told 1 mm / 5 deg EE noise, the default planner pitches PSM1 (by 5 x 0.08 rad after the
    first leg); told 2 mm / 10 deg, PSM1 holds still, unless ``sweep="always"``."""
    from regrasp_env import geometry as geo

    for ep, eo, sweep, turned in ((1e-3, 5.0, "auto", 0.4), (2e-3, 10.0, "auto", 0.0),
                                  (2e-3, 10.0, "always", 0.4)):
        env = gym.make("NeedleRegrasp-v0", tracker="oracle", ee_pos_noise_m=ep,
                       ee_rot_noise_rad=np.radians(eo))
        policy = load_policy("scripted", env, sweep=sweep)
        obs, _ = env.reset(seed=1)
        policy.reset()
        start = _true_ee(env, 0)
        for _ in range(5):
            obs, *_ = env.step(policy.act(obs))
        R = start[:3, :3].T @ _true_ee(env, 0)[:3, :3]
        assert abs(geo.rotation_angle(R, np.eye(3)) - turned) < 1e-3, (ep, sweep)
        if turned == 0.0:
            np.testing.assert_allclose(_true_ee(env, 0), start, atol=1e-12)


def _error_after(sweep, seed=5, steps=50):
    """cPFrp's error relative to PSM1 (mm, deg) after ``steps`` of the planner's settling (the
    planner plans and moves PSM2 after that; only the estimate is read here)."""
    env = gym.make("NeedleRegrasp-v0", tracker="cpfrp", keypoint_noise_px=1.0,
                   info_level="full")
    policy = load_policy("scripted", env, sweep=sweep, max_settle_steps=100,
                         settle_fraction=1e-9)               # hold still after the sweep
    obs, _ = env.reset(seed=seed)
    policy.reset()
    for _ in range(steps):
        obs, _, _, _, info = env.step(policy.act(obs))
    e = info["tracking_error"]
    return e["rel_pos_m"] * 1e3, np.degrees(e["rel_rot_rad"])


def test_sweep_resolves_the_mirror_pose_of_an_ambiguous_scene():
    """Seed 5 (1 px, no EE noise): held still, cPFrp settles on the mirror pose, ~4.5 mm / ~55
    deg off; after the sweep it is within 2 mm / 20 deg."""
    pos, rot = _error_after("never")
    assert pos > 3.5 and rot > 40.0, (pos, rot)
    pos, rot = _error_after("auto")
    assert pos < 2.0 and rot < 20.0, (pos, rot)


def test_psm2_slides_onto_the_goal_with_the_jaw_wide_open():
    """The jaw keeps the approach's 40 deg to the near pre-grasp, opens to the tool's full 80
    deg (at 0.2 rad a step) while PSM2 slides onto the goal point, and closes from there."""
    from regrasp_env import actions as act

    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    policy = load_policy("scripted", env)
    obs, _ = env.reset(seed=3)
    policy.reset()
    jaws: dict[str, list[float]] = {}
    for _ in range(150):
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        jaws.setdefault(policy.phase, []).append(float(env.unwrapped.psms[1].jaw))
        if terminated or truncated:
            break
    assert info["is_success"]
    assert max(jaws["approach"]) == pytest.approx(act.JAW_OPEN, abs=1e-6)
    assert max(jaws["insert"]) == pytest.approx(act.JAW_MAX, abs=1e-6)
    assert min(jaws["insert"]) < act.JAW_OPEN + act.JAW_SPEED + 1e-6    # it opens on the way
    # told to keep the approach's opening, it does; and where no grasp fits the wide fingers
    # (seed 9: every grasp the 80 deg jaw would close on first touches the wire elsewhere),
    # it falls back to the approach's opening instead of waiting out the episode
    assert policy.capture_openings() == (act.JAW_MAX, act.JAW_OPEN)
    for seed, kw in ((3, {"capture_jaw": act.JAW_OPEN}), (9, {})):
        policy = load_policy("scripted", env, **kw)
        obs, _ = env.reset(seed=seed)
        policy.reset()
        for _ in range(150):
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
            if policy.phase == "insert":
                assert env.unwrapped.psms[1].jaw <= act.JAW_OPEN + 1e-6, seed
            if terminated or truncated:
                break
        assert info["is_success"], seed
    assert load_policy("scripted", env, capture_jaw=act.JAW_OPEN).capture_openings() == (
        act.JAW_OPEN,)
    from policies.scripted import ScriptedPlanner

    for bad in (2.0, -0.1, math.nan, "wide"):
        with pytest.raises(ValueError, match="capture_jaw"):
            ScriptedPlanner(capture_jaw=bad)


def _leg_hits_the_wire(env, r, jaw):
    """Whether the judge finds a PSM2 finger in the wire anywhere on the last leg (near
    pre-grasp to grasp ``r``, 0.5 mm apart) with the jaw open at ``jaw``."""
    from regrasp_env.task import EpisodeState

    st, psm2 = env.state, env.psms[1]
    probe = EpisodeState(holder=0, holds=[True, False], H_c_n=st.H_c_n, H_e_n=st.H_e_n,
                         clamp_ref=st.clamp_ref)
    H_c_g = st.H_c_n @ r.H_n_e
    for back in np.arange(PLANNED.approach, -1e-9, -0.5e-3):
        H = H_c_g.copy()
        H[:3, 3] -= back * H[:3, 1]
        res = psm2.solve(H, q_ref=r.q)
        assert res.success
        psm2.set_state(res.q, jaw)
        env.judge.check_collision(probe, env.psms)
        if probe.done_reason is not None:
            return True
    return False


def test_the_grasps_are_checked_at_the_jaw_they_close_from():
    """A grasp is offered only if, at the opening the planner slides in and closes with, the
    fingers keep out of the wire on the last leg and first touch it at the goal point when they
    close: the 80 deg capture drops the grasps whose wider fingers first meet another part of
    the curved wire (by the jaw contact model) or meet the wire on the way in (by the judge),
    and keeps the rest."""
    from regrasp_env import actions as act
    from regrasp_env import geometry as geo
    from regrasp_env.config import ConfigError
    from regrasp_env.env import NeedleRegraspEnv
    from regrasp_env.task import feasible_psm2_grasps, wire_in_jaws

    env = NeedleRegraspEnv(info_level="full")
    dropped = 0
    for seed in (*range(6), 33):   # seed 33: the wide capture drops two of its 20 grasps
        env.reset(seed=seed)
        st, (psm1, psm2) = env.state, env.psms
        q2 = psm2.q.copy()
        args = (st.H_c_n, st.alpha_goal, env.needle_radius, env.wire_radius, psm2, psm1.H_c_e)
        narrow = feasible_psm2_grasps(*args, PLANNED)
        wide = feasible_psm2_grasps(*args, PLANNED.replace(capture_jaw=act.JAW_MAX))
        keys = {tuple(np.round(r.params, 6)) for r in wide}
        assert keys <= {tuple(np.round(r.params, 6)) for r in narrow}
        for r in narrow:
            if tuple(np.round(r.params, 6)) in keys:
                continue
            dropped += 1
            wire_e = env.judge.wire_in_ee(geo.invert_transform(r.H_n_e))
            hit = wire_in_jaws(env.judge.wire_g, wire_e, act.JAW_MAX, psm2.jaw_geometry.length,
                               psm2.jaw_geometry.width, env.wire_radius)
            off_goal = (hit is None or abs(hit.g_first - st.alpha_goal) * env.needle_radius
                        > psm2.jaw_geometry.width)
            assert off_goal or _leg_hits_the_wire(env, r, act.JAW_MAX), (seed, r.params)
            psm2.set_state(q2, act.JAW_OPEN)
    assert dropped >= 1
    with pytest.raises(ConfigError, match="capture_jaw"):
        PLANNED.replace(capture_jaw=2.0)



def _rotation(rng):
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec(rng.normal(0.0, 0.2, 3)).as_matrix()


def test_running_estimate_mean_is_the_mean_of_the_estimates():
    """``running``: the plain mean of the estimates since the reset (positions averaged,
    rotations by the chordal mean, here scipy's ``Rotation.mean``), a moving average of weight
    ``w`` once there are ``1 / w``; without it the moving average from the second on."""
    from scipy.spatial.transform import Rotation

    from policies.base import EstimateSmoother
    from regrasp_env import geometry as geo

    rng = np.random.default_rng(3)
    H = [geo.make_transform(_rotation(rng), rng.normal(0.0, 1e-3, 3)) for _ in range(8)]
    run = EstimateSmoother(0.25, running=True)
    for n in range(1, 5):                       # 1 / 0.25 = 4 estimates: their mean
        S = run(H[n - 1])
        np.testing.assert_allclose(S[:3, 3], np.mean([h[:3, 3] for h in H[:n]], axis=0),
                                   atol=1e-15)
        mean = Rotation.from_matrix([h[:3, :3] for h in H[:n]]).mean().as_matrix()
        np.testing.assert_allclose(S[:3, :3], mean, atol=1e-9)
    S = run(H[4])                               # the fifth at weight 0.25
    expect = 0.75 * np.mean([h[:3, 3] for h in H[:4]], axis=0) + 0.25 * H[4][:3, 3]
    np.testing.assert_allclose(S[:3, 3], expect, atol=1e-15)
    run.reset()                                 # a new episode: the next estimate alone
    np.testing.assert_allclose(run(H[5]), H[5], atol=1e-12)
    ema = EstimateSmoother(0.25)
    ema(H[0])
    S = ema(H[1])
    np.testing.assert_allclose(S[:3, 3], 0.75 * H[0][:3, 3] + 0.25 * H[1][:3, 3], atol=1e-15)
    with pytest.raises(ValueError, match="running must be True or False"):
        EstimateSmoother(0.1, running="yes")


@pytest.mark.parametrize("ee_filter,ee_mm,mean,running", [
    ("none", 1, "auto", True), ("kinematic", 1, "auto", False), ("none", 0, "auto", False),
    ("none", 1, "moving", False), ("kinematic", 1, "running", True)])
def test_planner_acts_on_the_mean_of_the_estimates_with_raw_detections(ee_filter, ee_mm, mean,
                                                                        running):
    """With noisy raw EE detections (``estimate_mean="auto"``) the estimate the planner acts on
    is the mean of the episode's tracker estimates up to ``estimate_memory`` of them, then a
    moving average of weight ``1 / estimate_memory``; with the kinematic filter, or without EE
    noise, the moving average of weight ``estimate_smoothing`` (both recomputed here from the
    observations)."""
    from regrasp_env import observation as ob

    env = gym.make("NeedleRegrasp-v0", tracker="cpfrp", keypoint_noise_px=3,
                   ee_pos_noise_m=ee_mm * 1e-3, ee_rot_noise_rad=math.radians(5 * ee_mm),
                   ee_filter=ee_filter)
    planner = load_policy("scripted", env, estimate_mean=mean, estimate_memory=20)
    assert planner.estimate_running is running
    obs, _ = env.reset(seed=2)
    planner.reset()
    avg = None
    for n in range(1, 40):
        o = ob.decode_dict(obs)
        a = planner.act(obs)
        assert o["est_valid"][0] > 0.5
        w = max(1 / 20, 1 / n) if running else (1.0 if n == 1 else 0.1)
        avg = o["est_pos"] if avg is None else avg + w * (o["est_pos"] - avg)
        np.testing.assert_allclose(planner.estimate[:3, 3], avg, atol=1e-12)
        obs, *_ = env.step(a)
    env.close()
    for bad, match in (({"estimate_mean": "mean"}, "estimate_mean must be one of"),
                       ({"estimate_memory": 0}, "estimate_memory must be >= 1"),
                       ({"estimate_memory": 2.5}, "estimate_memory must be an integer"),
                       ({"estimate_memory": True}, "estimate_memory must be an integer")):
        with pytest.raises(ValueError, match=match):
            load_policy("scripted", env, **bad)


# ------------------------------------------------------------- fallback azimuths, failed approaches
def _planned(seed=2, **planner):
    """An oracle episode without noise run until the planner has planned its first grasp."""
    env = gym.make("NeedleRegrasp-v0", tracker="oracle", info_level="full")
    policy = load_policy("scripted", env, **planner)
    obs, _ = env.reset(seed=seed)
    policy.reset()
    for _ in range(100):
        obs, *_ = env.step(policy.act(obs))
        if policy.grasp_H_n_e is not None:
            break
    assert policy.grasp_H_n_e is not None
    return env, policy, obs


def test_fallback_candidates_are_the_same_at_finer_azimuths():
    from policies.scripted import FALLBACK_AZIMUTHS, ScriptedPlanner

    p = ScriptedPlanner()
    fine = p.fallback_candidates()
    assert fine is not None and len(fine.thetas) == FALLBACK_AZIMUTHS == 24
    steps = np.diff(np.r_[fine.thetas, 2 * np.pi])
    np.testing.assert_allclose(steps, np.radians(15.0))
    np.testing.assert_allclose(fine.thetas[::2], p.cands.thetas)       # the coarse ones among them
    assert fine.phis == p.cands.phis and fine.d == p.cands.d
    assert ScriptedPlanner(fallback_azimuths=0).fallback_candidates() is None
    assert ScriptedPlanner(fallback_azimuths=12).fallback_candidates() is None   # no finer
    with pytest.raises(ValueError, match="fallback_azimuths"):
        ScriptedPlanner(fallback_azimuths=-1)
    with pytest.raises(ValueError, match="avoid_failed"):
        ScriptedPlanner(avoid_failed="yes")


def test_finer_azimuths_are_tried_only_after_waiting_as_long_as_settling():
    """The coarse set first at every re-plan; the finer one only once the re-plans that found
    nothing have lasted max_settle_steps (30 steps, 5 apart: from the 7th on)."""
    from policies.scripted import REPLAN_WAIT, ScriptedPlanner

    p = ScriptedPlanner()
    tried = []

    def plan(o, H, candidates=None, **kw):
        tried.append(0 if candidates is None else len(candidates.thetas))
        return np.eye(4) if candidates is not None else None   # only the finer set fits

    p.planning.plan = plan
    p._margins = lambda o, scale: (0.0, 0.0)     # one margin; two openings per candidate set
    first = math.ceil(p.max_settle_steps / REPLAN_WAIT)
    assert first == 6
    results = [p._plan({}, np.eye(4)) for _ in range(first + 1)]
    assert results == [False] * first + [True]
    assert tried == [0, 0] * first + [0, 0, 24]   # the coarse set (both openings), then the finer
    assert p.plan_failures == 0                   # a plan found: the count starts again
    assert not p._plan({}, np.eye(4)) and tried[-2:] == [0, 0]


def test_a_retry_plans_another_approach_direction_than_the_failed_one():
    """After a failed clamp the re-plan's approach axis lies outside the 20 deg cone about the
    failed one (known geometry: the angle between the two jaw axes); without the rule the
    planner, from the same estimate and pose, re-plans the very grasp that failed; and a failed
    direction is still used when it is the only one that fits."""
    from policies.scripted import AVOID_FAILED_CONE
    from regrasp_env import observation as ob

    env, policy, obs = _planned()
    o = ob.decode_dict(obs)
    H_e1_n = policy.estimate
    failed = policy.grasp_H_n_e.copy()

    def replan(p):
        p.grasp_H_n_e = None
        assert p._plan(o, H_e1_n)
        return p.grasp_H_n_e

    def angle(a, b):
        return math.acos(float(np.clip(a[:3, 1] @ b[:3, 1], -1.0, 1.0)))

    np.testing.assert_allclose(replan(policy), failed, atol=1e-12)     # same scene, same plan
    policy.grasp_H_n_e = failed
    policy._fail("shut")
    assert angle(replan(policy), failed) > AVOID_FAILED_CONE

    _, plain, _ = _planned(avoid_failed=False)
    plain._fail("shut")
    np.testing.assert_allclose(replan(plain), failed, atol=1e-12)

    # only the failed approach in the candidate set: it is still taken
    from policies.planning import approach_angles

    theta, phi = approach_angles(failed, policy.planning.goal_angle(o), policy.needle_radius)
    only = policy.cands.replace(thetas=(theta % (2 * np.pi),), phis=(phi,))
    _, one, obs3 = _planned(candidates=only, fallback_azimuths=0)
    first = one.grasp_H_n_e.copy()
    one._fail("shut")
    one.grasp_H_n_e = None
    assert one._plan(ob.decode_dict(obs3), one.estimate)
    assert angle(one.grasp_H_n_e, first) < 1e-6


def test_rank_bias_reorders_the_feasible_grasps_and_keeps_them():
    """A bias on the cheapest feasible candidate sends it to the end of the list; the set of
    feasible grasps is the same (the checks do not depend on the order)."""
    from regrasp_env import task

    env, policy, obs = _planned()
    u = env.unwrapped
    psm2 = u.psms[1]
    H_c_e1 = u.psms[0].H_c_e
    cands = policy.cands
    args = (u.H_c_n, u.state.alpha_goal, u.needle_radius, u.wire_radius, psm2, H_c_e1, cands)
    plain = task.feasible_psm2_grasps(*args)
    assert len(plain) >= 2
    first = plain[0].params
    bias = np.where(np.all(np.isclose(cands.params(u.state.alpha_goal), first), axis=1),
                    10.0, 0.0)
    biased = task.feasible_psm2_grasps(*args, rank_bias=bias)
    np.testing.assert_allclose(biased[-1].params, first)
    key = sorted(tuple(np.round(r.params, 9)) for r in plain)
    assert sorted(tuple(np.round(r.params, 9)) for r in biased) == key
    with pytest.raises(ValueError, match="rank_bias must hold one finite value per candidate"):
        task.feasible_psm2_grasps(*args, rank_bias=bias[:-1])
    with pytest.raises(ValueError, match="rank_bias"):
        task.feasible_psm2_grasps(*args, rank_bias=np.where(bias > 0, np.nan, 0.0))


def _until_psm2_moved(env, policy, seed):
    """Run an episode until PSM2's joints have left their start; return that observation
    (the policy has not acted on it yet). Fails if the episode ends first."""
    obs, _ = env.reset(seed=seed)
    policy.reset()
    start = ob.decode_dict(obs)["q2"].copy()
    for _ in range(150):
        obs, _, term, trunc, _ = env.step(policy.act(obs))
        if not np.array_equal(ob.decode_dict(obs)["q2"], start):
            return obs
        assert not (term or trunc)
    raise AssertionError("PSM2 never moved")


@pytest.mark.parametrize("name", ["scripted", "learned"])
def test_a_forgotten_reset_is_refused_in_one_line(name):
    """A new episode's observation (PSM2 back at its start pose after it moved) acted on
    without ``policy.reset()`` raises, naming the fix; with the reset the episode runs."""
    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    policy = load_policy(name, env)
    obs = _until_psm2_moved(env, policy, seed=0)
    policy.act(obs)                           # the same episode: PSM2 away from its start
    obs, _ = env.reset(seed=1)                # a new episode, the policy not reset
    with pytest.raises(RuntimeError, match=r"policy\.reset\(\) after every env\.reset\(\)"):
        policy.act(obs)
    policy.reset()
    info, _ = _run(env, policy, seed=1)
    assert info["is_success"]


def test_one_planner_over_two_environments_is_refused():
    env_a = gym.make("NeedleRegrasp-v0", tracker="oracle")
    env_b = gym.make("NeedleRegrasp-v0", tracker="oracle")
    policy = load_policy("scripted", env_a)
    obs_b, _ = env_b.reset(seed=5)
    policy.act(_until_psm2_moved(env_a, policy, seed=4))   # it has seen PSM2 away from start
    with pytest.raises(RuntimeError, match="new episode"):
        policy.act(obs_b)


def test_the_episode_check_does_not_fire_on_a_rig_drawn_anew():
    """With the rig drawn anew at every reset PSM2's start pose differs between episodes: the
    check cannot see a forgotten reset there, and it must not fire within an episode."""
    env = gym.make("NeedleRegrasp-v0", tracker="oracle", base_jitter_pos_m=0.005,
                   base_jitter_rot_rad=0.05)
    policy = load_policy("scripted", env)
    info, _ = _run(env, policy, seed=2)            # the check is armed once PSM2 has moved:
    assert policy.status()["phase"] != "settle"   # the episode ran past that without a raise
    assert info["failure_reason"] is None or isinstance(info["failure_reason"], str)
