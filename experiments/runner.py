"""Running a grid's episodes: one episode (:func:`run_task`) and the backends that run many.

:func:`run_task` is a pure function of its task (a dict of :data:`experiments.grid.TASK_FIELDS`):
it builds (or reuses) the environment and policy of the task's cell, resets with the task's seed,
runs the policy until the episode ends and returns the episode's *record*: the task's fields plus

    success          bool, judged on the true state
    failure_reason   None on success, else one of :data:`regrasp_env.task.FAILURE_REASONS`
    failure_detail   (failed episodes) which contact, for a collision ("psm2 finger in the
                     wire", "the tools touch"), else None
    policy_phase     (planner-based policies, :meth:`policies.base.Policy.status`) the phase of
                     the policy's last action: where a failed episode failed
    failed_clamps    (same) clamp attempts the policy's verification rejected (each one retried)
    steps            episode length (steps)
    seconds          wall time of the rollout (s); ms_per_step the same per step (ms)
    scene            {"grasp_state": PSM1's initial grasp state (4,), "alpha_goal": goal (rad)}
    error_at_grasp   tracking errors (:mod:`experiments.metrics` keys, mm / deg) at the first
                     step PSM2 holds the needle, else at the last step; plus "grasped" (bool)
    mean_error       {"pos_mm", "rel_pos_mm"}: position errors averaged over the episode

(the last two only with a tracker that reports errors, i.e. not ``none``). Environments and
policies are cached per process (:func:`make_env_and_policy`, at most :data:`CACHE_SIZE` cells),
so consecutive episodes of a cell reuse them; reset fully reseeds, so the cache does not change
results.

Backends, all calling ``on_result(record)`` in the calling process as episodes finish (in any
order): :func:`run_serial`, :func:`run_pool` (``multiprocessing`` with the *spawn* start method, so
each worker has its own PyBullet client; torch limited to one thread per worker) and
:func:`run_ray` (Ray tasks, on a local or an existing cluster). :func:`run_tasks` picks one.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from experiments.grid import (
    OPTIONAL_TASK_FIELDS,
    TASK_FIELDS,
    Grid,
    Task,
    told_noise,
    tracker_name,
)
from experiments.metrics import to_display_units
from experiments.report import initial_scene
from regrasp_env.config import ConfigError
from regrasp_env.perception import TrackerError

Record = dict[str, Any]
"""One finished episode (see the module docstring)."""
OnResult = Callable[[Record], None]

CACHE_SIZE = 4
"""Cells whose environment and policy stay alive per process."""

_ENV_CACHE: dict[tuple[Any, ...], tuple[Any, Any]] = {}


def env_kwargs(task: Task) -> dict[str, Any]:
    """Keyword arguments of ``gymnasium.make("NeedleRegrasp-v0", ...)`` for a task, in SI units.

    :param task: a task of :meth:`experiments.grid.Grid.tasks`.
    """
    spec = task["tracker_spec"]
    spec = None if str(spec).lower() == "none" else spec
    kwargs: dict[str, Any] = {
        "tracker": spec, "keypoint_noise_px": task["keypoint_noise_px"],
        "ee_pos_noise_m": task["ee_pos_noise_mm"] * 1e-3,
        "ee_rot_noise_rad": math.radians(task["ee_rot_noise_deg"]),
        "max_episode_steps": task["max_steps"],
        "needle_radius": task["needle_radius_mm"] * 1e-3,
        "end_on_failure": True,       # a failed episode is over for the table
        "info_level": "full",         # the truth and the tracking errors for the record
    }
    overrides: dict[str, Any] = {}
    if task.get("n_particles") and spec is not None and str(spec).lower() != "oracle":
        overrides["n_particles"] = int(task["n_particles"])
    name, told = tracker_name(spec)
    if name is not None:
        kwargs["tracker"] = name
        if told:      # told the cell's noise, as in the tracking experiment
            overrides.update(told_noise(name, task["ee_pos_noise_mm"], task["ee_rot_noise_deg"],
                                        task["keypoint_noise_px"]))
    if overrides:
        kwargs["tracker_overrides"] = overrides
    if task.get("keypoints", "projected") != "projected":
        kwargs["keypoints"] = task["keypoints"]
    if task.get("ee_filter", "none") != "none":
        kwargs["ee_filter"] = task["ee_filter"]
    if task.get("base_jitter"):
        pos_mm, rot_deg = task["base_jitter"]
        kwargs["base_jitter_pos_m"] = pos_mm * 1e-3
        kwargs["base_jitter_rot_rad"] = math.radians(rot_deg)
    return kwargs


def make_env_and_policy(task: Task) -> tuple[Any, Any]:
    """The (cached) environment and policy of a task's cell.

    :param task: a task of :meth:`experiments.grid.Grid.tasks`.
    :return: ``(env, policy)``; the env is a registered ``NeedleRegrasp-v0``.
    """
    import gymnasium as gym

    import regrasp_env  # noqa: F401  (registers the environment)
    from policies import load_policy
    from trackers.registry import load_tracker_modules

    load_tracker_modules(task.get("tracker_modules") or ())   # a user's trackers, once each
    planner = dict(task.get("planner") or {})
    key = tuple(task[k] for k in ("tracker_spec", "ee_pos_noise_mm", "ee_rot_noise_deg",
                                  "keypoint_noise_px", "policy", "n_particles", "max_steps",
                                  "keypoints", "ee_filter", "needle_radius_mm")) + (
        json.dumps(planner, sort_keys=True), json.dumps(task.get("base_jitter")))
    if key not in _ENV_CACHE:
        while len(_ENV_CACHE) >= CACHE_SIZE:
            _, (old_env, _) = _ENV_CACHE.popitem()
            old_env.close()
        env = gym.make("NeedleRegrasp-v0", **env_kwargs(task))
        _ENV_CACHE[key] = (env, load_policy(task["policy"], env, **planner))
    return _ENV_CACHE[key]


def episode_name(task: Task) -> str:
    """A task in a few words: tracker, noise levels, EE filter, policy, seed."""
    return (f"tracker {task['tracker']}, sigma_n {task['keypoint_noise_px']:g} px, EE noise "
            f"{task['ee_pos_noise_mm']:g} mm / {task['ee_rot_noise_deg']:g} deg, ee_filter "
            f"{task['ee_filter']}, policy {task['policy']}, seed {task['seed']}")


def run_task(task: Task) -> Record:
    """Run one episode and return its record (a pure function of the task).

    :param task: a task of :meth:`experiments.grid.Grid.tasks`.
    :raises regrasp_env.perception.TrackerError: the tracker returned an unusable estimate (the
        message names the episode).
    """
    env, policy = make_env_and_policy(task)
    steps = 0
    at_grasp = None
    errors = []
    try:
        obs, info = env.reset(seed=task["seed"])
        scene = initial_scene(info)
        policy.reset()
        t0 = time.perf_counter()
        while True:
            obs, reward, term, trunc, info = env.step(policy.act(obs))
            steps += 1
            err = info.get("tracking_error")
            if err is not None:
                errors.append(err)
                if at_grasp is None and info["holds"][1]:
                    at_grasp = err
            if term or trunc:
                break
    except TrackerError as exc:   # the message names the episode
        raise TrackerError(f"{exc} (episode: {episode_name(task)})") from None
    seconds = time.perf_counter() - t0
    reason = None if info["is_success"] else (info.get("failure_reason") or "timeout")
    rec: Record = {k: task[k] for k in TASK_FIELDS + OPTIONAL_TASK_FIELDS if k in task}
    rec.update({"success": bool(info["is_success"]), "failure_reason": reason, "steps": steps,
                "seconds": seconds, "ms_per_step": 1e3 * seconds / steps, "scene": scene})
    if not rec["success"]:
        rec["failure_detail"] = info.get("failure_detail")
    status = policy.status() if hasattr(policy, "status") else {}
    if status:
        rec["policy_phase"] = str(status["phase"])
        rec["failed_clamps"] = int(status["failed_clamps"])
    if errors:
        last = at_grasp if at_grasp is not None else errors[-1]
        rec["error_at_grasp"] = {**to_display_units(last), "grasped": at_grasp is not None}
        rec["mean_error"] = to_display_units(
            {k: float(np.mean([e[k] for e in errors])) for k in ("pos_m", "rel_pos_m")})
    return rec


SCENE_CHECKS = 2
"""Recorded episodes whose initial scene :func:`scene_mismatch` replays before a run resumes."""


def scene_mismatch(records: Sequence[Record], where: str, n: int = SCENE_CHECKS) -> str | None:
    """Whether a run was recorded with an environment that resets differently: ``None``, or
    one line naming the file, the seed and the difference.

    A run directory can outlive the code that wrote it: when the environment's scene sampler (or
    anything else that reset depends on) has changed since, the same seed starts another
    episode, and a resumed run would mix episodes of two versions in one table. For up to ``n``
    recorded episodes (the lowest seeds) this resets the episode's environment with its seed and
    compares the initial scene with the recorded one (PSM1's grasp state and the goal, to 1e-9).
    Records without a scene (older runs) are not checked.

    :param records: the recorded episodes.
    :param where: the file they come from (for the message).
    """
    seen: set[int] = set()
    picked = []
    for rec in sorted((r for r in records if "scene" in r), key=lambda r: r["seed"]):
        if rec["seed"] not in seen:
            seen.add(rec["seed"])
            picked.append(rec)
        if len(picked) >= n:
            break
    for rec in picked:
        env, _ = make_env_and_policy({k: rec[k] for k in TASK_FIELDS + OPTIONAL_TASK_FIELDS
                                      if k in rec})
        scene = initial_scene(env.reset(seed=rec["seed"])[1])
        now, then = (np.array([*sc["grasp_state"], sc["alpha_goal"]], dtype=float)
                     for sc in (scene, rec["scene"]))
        if now.shape != then.shape or not np.allclose(now, then, rtol=0.0, atol=1e-9):
            return (f"{where}: recorded with an environment that resets seed {rec['seed']} to "
                    f"another scene (grasp state and goal {np.round(then, 6).tolist()}, now "
                    f"{np.round(now, 6).tolist()})")
    return None


def check_needle_radius(radius_mm: float, where: str) -> None:
    """Check a needle radius against the environment's range
    (:data:`regrasp_env.env.NEEDLE_RADIUS_RANGE`, the one place it is defined).

    :param radius_mm: needle radius (mm).
    :param where: what the message names as the source of the value (a flag or a file).
    :raises ConfigError: the environment refuses the radius.
    """
    from regrasp_env.env import NEEDLE_RADIUS_RANGE

    lo, hi = (1e3 * r for r in NEEDLE_RADIUS_RANGE)
    if not lo <= radius_mm <= hi:
        raise ConfigError(f"{where}: the needle radius must be between {lo:g} mm and {hi:g} mm "
                          f"(the range in which the environment finds scenes), "
                          f"got {radius_mm:g} mm")


def check_setup(grid: Grid, radius_source: str = "needle_radius_mm") -> None:
    """Build each distinct environment/policy once in this process, so bad input (an unknown
    tracker or policy, an invalid tracker config file, a refused radius) fails before anything
    runs. Tracker config files are read by :mod:`trackers.config` (strict YAML, errors naming the
    file); everything raised is a ``ValueError`` (or ``FileNotFoundError``, ``ImportError``).

    :param grid: the grid to check.
    :param radius_source: what an error about the needle radius names (a flag or a file).
    :raises ValueError: the first problem found (tracker configs are ConfigErrors naming the file).
    """
    check_needle_radius(grid.needle_radius_mm, radius_source)
    for t in {t["tracker_spec"]: t for t in grid.tasks()}.values():
        make_env_and_policy(t)


# ----------------------------------------------------------------------------------- backends
BACKENDS: tuple[str, ...] = ("local", "ray")


def check_backend(backend: str) -> None:
    """Check that a backend is known and installed, before anything runs.

    :param backend: ``"local"`` or ``"ray"``.
    :raises ValueError: an unknown backend.
    :raises ImportError: Ray is not installed.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "ray":
        _import_ray()


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ImportError("the Ray backend needs Ray: pip install 'needle-regrasp[ray]'") \
            from exc
    return ray


def run_serial(tasks: Sequence[Task], on_result: OnResult) -> None:
    """Run the tasks one after the other in this process.

    :param tasks: tasks to run.
    :param on_result: called with each record as soon as its episode ends.
    """
    for t in tasks:
        on_result(run_task(t))


def _worker_init() -> None:
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def run_pool(tasks: Sequence[Task], on_result: OnResult, jobs: int) -> None:
    """Run the tasks in ``jobs`` spawned worker processes (records arrive in any order).

    :param tasks: tasks to run.
    :param on_result: called in this process with each record as it arrives.
    :param jobs: number of worker processes.
    """
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # a fresh PyBullet client per worker process
    with ctx.Pool(jobs, initializer=_worker_init) as pool:
        for rec in pool.imap_unordered(run_task, tasks, chunksize=1):
            on_result(rec)


def run_ray(tasks: Sequence[Task], on_result: OnResult, address: str | None, jobs: int) -> None:
    """Run the tasks as Ray tasks (one CPU each).

    :param tasks: tasks to run.
    :param on_result: called in this process with each record as it arrives.
    :param address: address of an existing Ray cluster; ``None`` starts a local one.
    :param jobs: CPUs of the local cluster (ignored with ``address``).
    :raises ImportError: Ray is not installed.
    """
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=jobs, include_dashboard=False, log_to_driver=False)
        started = True
    remote = ray.remote(num_cpus=1)(run_task)
    pending = [remote.remote(t) for t in tasks]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    rec = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    if isinstance(exc.cause, TrackerError):   # its one line, not Ray's dump
                        raise TrackerError(str(exc.cause)) from None
                    raise
                on_result(rec)
    finally:
        for ref in pending:
            ray.cancel(ref)
        if started:
            ray.shutdown()


def run_tasks(tasks: Sequence[Task], on_result: OnResult, backend: str = "local", jobs: int = 1,
              ray_address: str | None = None) -> None:
    """Run tasks on a backend: ``"ray"``, or ``"local"`` (serial for one job or one task, else a
    process pool).

    :param tasks: tasks to run.
    :param on_result: called in this process with each record as it arrives.
    :param backend: ``"local"`` or ``"ray"``.
    :param jobs: worker processes (local) or CPUs of a local Ray cluster.
    :param ray_address: address of an existing Ray cluster.
    """
    check_backend(backend)
    if backend == "ray":
        run_ray(tasks, on_result, ray_address, jobs)
    elif jobs > 1 and len(tasks) > 1:
        run_pool(tasks, on_result, jobs)
    else:
        run_serial(tasks, on_result)
