"""Training of the learned regrasp policy (:class:`policies.learned.LearnedPolicy`).

The policy is a TD3 actor (stable-baselines3 ``MultiInputPolicy``) on ``NeedleRegrasp-v0``'s
goal-conditioned observation, augmented by :class:`policies.learned.PolicyInputs`. It is trained
from the scripted planner in four stages (:mod:`policies.training.pipeline`):

1. demonstrations of the :class:`~policies.training.teacher.Teacher` (the planner reshaped so that
   its action is a function of the policy's inputs), with DART noise;
2. behaviour cloning of the actor;
3. DAgger: the cloned policy acts, the teacher labels, the actor is cloned again;
4. TD3 + HER fine-tuning with the TD3+BC actor loss (:class:`~policies.training.td3bc.TD3BC`),
   from a replay buffer pre-filled with every transition so far and a pre-trained critic. Only
   a success ends an episode for the learner: a failure counts as a time-out
   (:class:`~policies.training.wrappers.FailureAsTimeout`).

Modules: :mod:`~policies.training.config` (:class:`TrainConfig`, the files
``configs/train/*.yaml``), :mod:`~policies.training.teacher`, :mod:`~policies.training.data`
(episodes, rollouts, behaviour cloning, replay-buffer prefill), :mod:`~policies.training.td3bc`,
:mod:`~policies.training.wrappers` (:class:`FailureAsTimeout`, :class:`EnvVariants` for training
over several conditions), :mod:`~policies.training.pipeline` (the stages and :func:`train`),
:mod:`~policies.training.records` (``log.csv``, ``curve.png``, ``meta.json``).
``scripts/train.py`` is the command line::

    python scripts/train.py --config configs/train/td3_her_noisy.yaml --out runs/noisy

or, from Python::

    from policies.training import load_train_config, train
    cfg = load_train_config("configs/train/td3_her.yaml").replace(total_timesteps=5000)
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
from policies.training.teacher import Teacher
from policies.training.wrappers import EnvVariants, FailureAsTimeout, make_raw_env, make_train_env

__all__ = ["DEFAULT_ENV_ID", "TD3BC", "EnvVariants", "Episodes", "FailureAsTimeout", "Teacher",
           "TrainConfig", "behaviour_clone", "build_model", "evaluate", "load_train_config",
           "make_raw_env", "make_train_env", "prefill", "resolve_config", "rollout",
           "save_model", "train"]
