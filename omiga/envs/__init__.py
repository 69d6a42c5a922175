"""Environment adapters: vectorised, auto-resetting, numpy in and out (see :mod:`omiga.envs.base`)."""

from omiga.envs.base import EnvSpec, StepResult, VecEnv
from omiga.envs.mamujoco import MaMuJoCoVecEnv, mamujoco_spec

__all__ = ["EnvSpec", "StepResult", "VecEnv", "MaMuJoCoVecEnv", "mamujoco_spec"]
