"""Environment adapters: vectorised, auto-resetting, numpy in and out (see :mod:`omiga.envs.base`)."""

from omiga.envs.base import EnvSpec, StepResult, VecEnv
from omiga.envs.mamujoco import MaMuJoCoVecEnv, mamujoco_spec

__all__ = ["EnvSpec", "StepResult", "VecEnv", "MaMuJoCoVecEnv", "mamujoco_spec", "make_vec_env", "ENV_FAMILIES",
           "DISCRETE_ENV_FAMILIES"]

ENV_FAMILIES = ("mamujoco", "smax", "smac", "polygame")
DISCRETE_ENV_FAMILIES = ("smax", "smac")
"""The families whose agents take discrete actions (MaMuJoCo's are continuous)."""


def make_vec_env(env: str, scenario: str, agent_conf: str, num_envs: int, agent_obsk: int | None = 1,
                 episode_limit: int | None = 1000) -> VecEnv:
    """E copies of the named task (the environment family decides the adapter).

    ``smax`` and ``smac`` maps and the diagnostic game's ``polygame`` scenarios have no agent layout or observation
    depth; ``episode_limit`` None takes the map's own (SMAC's) or the game's (its number of rounds, which a larger
    limit does not extend).
    """
    if env == "mamujoco":
        return MaMuJoCoVecEnv(scenario, agent_conf, num_envs, agent_obsk, 1000 if episode_limit is None else episode_limit)
    if env == "smax":
        from omiga.envs.smax import SmaxVecEnv  # jaxmarl is imported only for SMAX tasks

        return SmaxVecEnv(scenario, num_envs, episode_limit)
    if env == "smac":
        from omiga.envs.smac import SmacVecEnv

        return SmacVecEnv(scenario, num_envs, episode_limit)
    if env == "polygame":
        from omiga.envs.polygame import PolygameVecEnv

        return PolygameVecEnv(scenario, agent_conf, num_envs, episode_limit)
    from omiga.errors import OmigaInputError

    raise OmigaInputError("env", f"no environment adapter for '{env}' (known: {', '.join(ENV_FAMILIES)})")
