"""Environment adapters: vectorised, auto-resetting, numpy in and out (see :mod:`omiga.envs.base`)."""

from omiga.envs.base import EnvSpec, StepResult, VecEnv
from omiga.envs.mamujoco import MaMuJoCoVecEnv, mamujoco_spec

__all__ = ["EnvSpec", "StepResult", "VecEnv", "MaMuJoCoVecEnv", "mamujoco_spec", "make_vec_env"]


def make_vec_env(env: str, scenario: str, agent_conf: str, num_envs: int, agent_obsk: int | None = 1,
                 episode_limit: int = 1000) -> VecEnv:
    """E copies of the named task (the environment family decides the adapter)."""
    if env == "mamujoco":
        return MaMuJoCoVecEnv(scenario, agent_conf, num_envs, agent_obsk, episode_limit)
    from omiga.errors import OmigaInputError

    raise OmigaInputError("env", f"no environment adapter for '{env}' yet (known: mamujoco)")
