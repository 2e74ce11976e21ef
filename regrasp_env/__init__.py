"""needle-regrasp environment package: geometry, camera, noise, PSM kinematics, simulation and the
``NeedleRegrasp-v0`` Gymnasium environment (registered on import).

In a process that has not imported this package (a ``SubprocVecEnv`` or pool worker started by
``spawn`` / ``forkserver``), use the module-qualified id ``"regrasp_env:NeedleRegrasp-v0"``:
gymnasium imports the package, and so registers the id, before it looks it up."""

from typing import Any

from gymnasium.envs.registration import WrapperSpec, register

ENV_IDS: list[str] = []

_VARIANTS: dict[str, dict[str, Any]] = {
    "NeedleRegrasp-v0": {},
}

for _env_id, _kwargs in _VARIANTS.items():
    register(id=_env_id, entry_point="regrasp_env.registration:make_env",
             max_episode_steps=150, kwargs=dict(_kwargs),
             additional_wrappers=(WrapperSpec("EpisodeLength",
                                              "regrasp_env.registration:EpisodeLength", {}),))
    ENV_IDS.append(_env_id)

__all__ = ["ENV_IDS"]
