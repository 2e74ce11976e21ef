"""Training of the learned regrasp policy (:class:`policies.learned.LearnedPolicy`): a residual
correction of PSM2's motion on top of the closed-loop scripted planner.

The network is a TD3 actor (stable-baselines3 ``MultiInputPolicy``) on ``NeedleRegrasp-v0``'s
goal-conditioned observation, augmented by :class:`policies.learned.PolicyInputs` (which runs the
planner). It is trained in three stages (:mod:`policies.training.pipeline`):

1. demonstrations of the planner (zero residual, with exploration noise);
2. behaviour cloning of the zero residual (the untrained policy is the planner);
3. TD3 with the TD3+BC actor loss (:class:`~policies.training.td3bc.TD3BC`), from a replay buffer
   pre-filled with the demonstrations and a pre-trained critic. A failure ends the episode with
   the value of the absorbing failed state (:class:`~policies.training.wrappers.AbsorbingFailure`).

Modules: :mod:`~policies.training.config` (:class:`TrainConfig`, the files
``configs/train/*.yaml``), :mod:`~policies.training.data` (episodes, rollouts, behaviour
cloning, replay-buffer prefill), :mod:`~policies.training.td3bc`,
:mod:`~policies.training.wrappers` (:class:`AbsorbingFailure`, :class:`EnvVariants` for training
over several conditions), :mod:`~policies.training.pipeline` (the stages and :func:`train`),
:mod:`~policies.training.records` (``log.csv``, ``curve.png``, ``meta.json``),
:mod:`~policies.training.compare` (checkpoints on the same fresh episodes, paired;
``scripts/compare_checkpoints.py``).
The command line is :mod:`experiments.cli.train` (``scripts/train.py``, or
``python -m experiments.cli.train`` from an installed package)::

    python scripts/train.py --config configs/train/residual_noisy.yaml --out runs/noisy

or, from Python::

    from policies.training import load_train_config, train
    cfg = load_train_config("configs/train/residual.yaml").replace(total_timesteps=5000)
    meta = train(cfg, "runs/mine")
"""

from policies.training.config import (
    DEFAULT_ENV_ID,
    TrainConfig,
    load_train_config,
    resolve_config,
)
from policies.training.data import Episodes, behaviour_clone, prefill, rollout
from policies.training.pipeline import evaluate, train
from policies.training.td3bc import TD3BC, build_model, save_model
from policies.training.wrappers import AbsorbingFailure, EnvVariants, make_raw_env, make_train_env

__all__ = ["DEFAULT_ENV_ID", "TD3BC", "AbsorbingFailure", "EnvVariants", "Episodes",
           "TrainConfig", "behaviour_clone", "build_model", "evaluate", "load_train_config",
           "make_raw_env", "make_train_env", "prefill", "resolve_config", "rollout",
           "save_model", "train"]
