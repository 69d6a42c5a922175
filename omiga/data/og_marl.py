"""og-marl's datasets (github.com/instadeepai/og-marl): flashbax Vaults, read with flashbax and converted to
:class:`~omiga.data.format.MultiAgentDataset` (``omiga datasets import --format og-marl-vault``).

**Where a vault lives.** og-marl's download helper (``og_marl/vault_utils/download_vault.py``) unzips each
scenario into ``<base>/<source>/<env>/<scenario>.vlt/``; each dataset of the scenario is a sub-folder named by
its uid (``Good``, ``Medium``, ``Poor``, ``Replay``, ``Expert``, ``Medium-Replay``, ...) that flashbax writes as
``metadata.json`` (the structure: every leaf's shape and dtype), ``manifest.ocdbt`` and ``d/`` (the data). Such
a folder is opened with ``flashbax.vault.Vault(vault_name="<scenario>.vlt", rel_dir=..., vault_uid=uid)``;
``.read()`` gives a flashbax ``TrajectoryBufferState`` whose ``.experience`` is the dict below.

**What a vault holds** (og-marl's recorders: ``og_marl/replay_buffers.py``, ``wrapped_environments/*``), with a
batch axis of 1 and T rows, N agents:

=========================  ======================  =================================================
``observations``           [1, T, N, O] f32        each agent's observation, zero-padded to the largest
``actions``                [1, T, N, A] f32        continuous actions (as the policy gave them), or
                           [1, T, N] i32           discrete action indices
``rewards``                [1, T, N]               the team reward, copied to every agent
``terminals``              [1, T, N]               the step ended the episode in a terminal state
``truncations``            [1, T, N]               the step ended the episode at the time limit
``infos.state``            [1, T, S] f32           the global state at the row's observation
``infos.legals``           [1, T, N, K] f32        SMAC: the legal actions at the row's observation
=========================  ======================  =================================================

Row t holds the observation o_t, the action taken and the reward and end flags of that step. An episode ends
at a row where every agent's terminal or truncation flag is set, and the next row is the next episode's first
(og-marl's ``get_length_start_end`` reads them so). Rows after the last end flag form a last episode the data
cut off (``truncated``).

**The observation after an episode's last step is not stored.** Every row is imported as a transition; an
episode's ``final_*`` rows repeat its last row (observation, state and legal actions), as the paper's SMAC
loader does (``import_smac_torch``). A terminal end never bootstraps from it; a truncated end bootstraps from
the value of its last observation instead of the next one.

**Time-limit ends.** gymnasium-robotics flags them as truncations (with the terminal flag too when the last
step also terminated: then terminal). og-marl's SMAC and multiagent_mujoco recorders flag them terminal; there an
episode of exactly the task's limit ended at the limit and is imported as ``truncated``, as the other importers
do. ``metadata.extra["episode_ends"]`` counts terminal, time-limit and cut-off ends.

**OMIGA's datasets as og-marl hosts them** (``omiga/mamujoco/*``, converted "from omiga format"): the rows of
the paper's HDF5 files (``mamujoco-hdf5`` in :mod:`omiga.data.importers`): each episode is its transitions
followed by a closing row, flagged terminal, that holds the observation after the last step and is no
transition (the paper's loader drops it; its action and reward are dropped here too). The observations are
the paper's global views, ``zscore(concat(state, one-hot id))`` per agent (obs_mode ``"global"``); the raw state
is recovered from them exactly (every agent's row must give the same state), and ``infos.state`` is not used.
An episode of exactly the time limit (1000 transitions) is ``truncated``. These data were collected under
MuJoCo 2.0 (mujoco-py, the v2 tasks), and og-marl's baselines clip their actions to [-1, 1] before training;
actions are kept as stored here, and ``metadata.extra["og_marl"]`` counts the entries outside [-1, 1].

:data:`TASKS` maps each supported vault (``<source>/<env>/<scenario>``) onto omiga's environment adapters.
"""

from __future__ import annotations

import contextlib
import io
import json
from ast import literal_eval
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from omiga.data.format import DatasetMetadata, MultiAgentDataset, check_finite
from omiga.data.importers import _decode_global_views, _paper_episodes, episode_ends
from omiga.data.memory import describe_array, require_memory
from omiga.errors import OmigaInputError

METADATA_FILE = "metadata.json"  # flashbax writes a vault's structure there
CHUNK_BYTES = 8 << 20  # bytes of vault data read, or of global views decoded (as float64), at a time
_CHUNK_WORK = 12  # peak memory of a chunk in multiples of its size (its reads' copies, the decoding's float64 arrays)

# The task's per-agent (observation sizes, action sizes), from omiga's adapter: the caller passes it, since the
# data layer sits below the environments (docs/architecture.md).
EnvSizes = Callable[[str, str, int], tuple[Sequence[int], Sequence[int]]]


@dataclass(frozen=True)
class VaultTask:
    """One og-marl dataset family and the omiga environment its data come from.

    Attributes:
        key: og-marl's ``<source>/<env>/<scenario>``, as its download folders name it.
        env: omiga's environment family, ``"mamujoco"`` or ``"smac"``.
        scenario: the task in that family (``"HalfCheetah"``, ``"3m"``).
        agent_conf: MaMuJoCo agent layout (``"2x3"``), ``""`` for SMAC.
        episode_limit: the task's time limit.
        simulator: what the data were collected with.
        layout: ``"recorded"`` (og-marl's recorders: every row a transition, local observations) or ``"omiga"``
            (the paper's rows: a closing row per episode, global views).
        local_view: the observations are the adapter's own local view (``agent_obsk=1``), zero-padded.
        no_eval: why omiga cannot evaluate policies trained on it (``""`` when it can).
    """

    key: str
    env: str
    scenario: str
    agent_conf: str
    episode_limit: int
    simulator: str
    layout: str = "recorded"
    local_view: bool = False
    no_eval: str = ""

    @property
    def discrete(self) -> bool:
        return self.env == "smac"


_GYMNASIUM = "gymnasium-robotics MaMuJoCo v1 (the v5 tasks on MuJoCo 3), the simulator of omiga's adapter"
_MULTIAGENT_MUJOCO = "multiagent_mujoco v1.1 (the v2 tasks on mujoco-py, MuJoCo 2.1)"
_MUJOCO_200 = "OMIGA's data: multiagent_mujoco (the v2 tasks on mujoco-py, MuJoCo 2.0)"
_OLD_LOCAL = ("its local observations are multiagent_mujoco's, not the local view of gymnasium-robotics' v5 tasks "
              "that omiga evaluates in")
_SMAC = "SMAC v1 (StarCraft II), as og-marl's SMACv1 wrapper records it"
_MAPPO_SMAC = "the MAPPO codebase's modified SMAC v1 (OMIGA's data)"
_MAPPO_SIZES = ("its observations and states are the MAPPO codebase's SMAC features (e.g. 124 / 780 entries on "
                "5m_vs_6m), not those of the SMAC that omiga's adapter runs (55 / 98)")


def _tasks() -> dict[str, VaultTask]:
    gym = [("2ant", "Ant", "2x4"), ("2halfcheetah", "HalfCheetah", "2x3"), ("2walker", "Walker2d", "2x3"),
           ("3hopper", "Hopper", "3x1"), ("4ant", "Ant", "4x2"), ("6halfcheetah", "HalfCheetah", "6x1")]
    old = [("2halfcheetah", "HalfCheetah", "2x3"), ("2ant", "Ant", "2x4"), ("4ant", "Ant", "4x2")]
    paper = [("6halfcheetah", "HalfCheetah", "6x1", ""), ("3hopper", "Hopper", "3x1", ""),
             ("2ant", "Ant", "2x4", "its observations hold MuJoCo 2.0's 111 Ant entries, which the v5 task (105) "
                                    "cannot give")]
    smac = [("3m", 60), ("8m", 120), ("5m_vs_6m", 70), ("2s3z", 120), ("3s5z_vs_3s6z", 170)]
    mappo_smac = [("2c_vs_64zg", 400), ("6h_vs_8z", 150), ("5m_vs_6m", 70), ("corridor", 400)]
    tasks = [VaultTask(f"og_marl/gymnasium_mamujoco/{name}", "mamujoco", scenario, conf, 1000, _GYMNASIUM,
                       local_view=True) for name, scenario, conf in gym]
    tasks += [VaultTask(f"og_marl/mamujoco/{name}", "mamujoco", scenario, conf, 1000, _MULTIAGENT_MUJOCO,
                        no_eval=_OLD_LOCAL) for name, scenario, conf in old]
    tasks += [VaultTask(f"omiga/mamujoco/{name}", "mamujoco", scenario, conf, 1000, _MUJOCO_200, layout="omiga",
                        no_eval=why) for name, scenario, conf, why in paper]
    tasks += [VaultTask(f"og_marl/smac_v1/{name}", "smac", name, "", limit, _SMAC) for name, limit in smac]
    tasks += [VaultTask(f"omiga/smac_v1/{name}", "smac", name, "", limit, _MAPPO_SMAC, no_eval=_MAPPO_SIZES)
              for name, limit in mappo_smac]
    return {task.key: task for task in tasks}


TASKS: dict[str, VaultTask] = _tasks()


# ------------------------------------------------------------------------------------------ finding it
def _uids(vault: Path) -> list[str]:
    return sorted(p.name for p in vault.iterdir() if p.is_dir() and not p.name.startswith("."))


def locate(path: str | Path, uid: str | None = None) -> tuple[Path, str]:
    """``(vault folder, uid)`` of ``path``: a ``<scenario>.vlt`` folder (``uid`` picks one of its datasets, needed
    when it holds several) or one of its uid folders."""
    path = Path(path)
    if not path.exists():
        raise OmigaInputError(path, "no such file or directory")
    if not path.is_dir():
        raise OmigaInputError(path, "is a file; an og-marl vault is a '<scenario>.vlt' folder of dataset folders")
    if path.parent.name.endswith(".vlt") or (path / METADATA_FILE).exists():
        if uid is not None and uid != path.name:
            raise OmigaInputError("--quality", f"'{uid}' names another dataset than the folder {path} given as SRC")
        return path.parent, path.name
    if not path.name.endswith(".vlt"):
        raise OmigaInputError(path, "is not an og-marl vault: expected a '<scenario>.vlt' folder (e.g. "
                                    "vaults/og_marl/smac_v1/3m.vlt) or one of its dataset folders (e.g. 3m.vlt/Good)")
    uids = _uids(path)
    if not uids:
        raise OmigaInputError(path, "holds no dataset folders (Good, Medium, ...): an incomplete download or unzip?")
    if uid is None:
        if len(uids) > 1:
            raise OmigaInputError("--quality", f"{path} holds {len(uids)} datasets ({', '.join(uids)}); pick one")
        return path, uids[0]
    if uid not in uids:
        raise OmigaInputError("--quality", f"{path} has no dataset '{uid}' (it holds: {', '.join(uids)})")
    return path, uid


def resolve_task(vault: Path, scenario: str | None = None) -> VaultTask:
    """The :data:`TASKS` entry of a vault: ``scenario`` (``<source>/<env>/<scenario>``, or a scenario name only one
    source has), else the vault's own path (``.../<source>/<env>/<scenario>.vlt``) or its name alone."""
    supported = ", ".join(TASKS)
    if scenario is not None:
        if scenario in TASKS:
            return TASKS[scenario]
        named = [task for task in TASKS.values() if task.key.rsplit("/", 1)[1] == scenario]
        if len(named) == 1:
            return named[0]
        if named:
            raise OmigaInputError("--scenario", f"'{scenario}' is in several sources ({', '.join(t.key for t in named)}); "
                                                "give one of them")
        raise OmigaInputError("--scenario", f"unknown og-marl dataset '{scenario}' (supported: {supported})")
    name = vault.name.removesuffix(".vlt")
    key = f"{vault.parent.parent.name}/{vault.parent.name}/{name}"
    if key in TASKS:
        return TASKS[key]
    named = [task.key for task in TASKS.values() if task.key.rsplit("/", 1)[1] == name]
    if len(named) == 1:
        return TASKS[named[0]]
    if named:
        raise OmigaInputError(vault, f"its folders do not say which og-marl dataset '{name}' is ({', '.join(named)}); "
                                     "pass --scenario SOURCE/ENV/SCENARIO")
    raise OmigaInputError(vault, f"og-marl dataset '{key}' has no mapping onto omiga's environments "
                                 f"(supported: {supported}; pass --scenario if its folders are named otherwise)")


# -------------------------------------------------------------------------------------------- reading
@dataclass(frozen=True)
class _Leaf:
    """One array of the vault as its metadata declares it: shape without the time axis, and dtype."""

    name: str
    shape: tuple[int, ...]
    dtype: np.dtype


def _leaf_shapes(where: Path, task: VaultTask) -> dict[str, _Leaf]:
    """The leaves the task needs, from the vault's ``metadata.json``, checked before any data are read."""
    meta = where / METADATA_FILE
    if not meta.is_file():
        held = ", ".join(sorted(p.name for p in where.iterdir())) or "nothing"
        raise OmigaInputError(where, f"has no {METADATA_FILE} (it holds: {held}): an incomplete download or unzip?")
    try:
        declared = json.loads(meta.read_text())
        shapes, dtypes = declared["structure_shape"], declared["structure_dtype"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as error:
        raise OmigaInputError(meta, f"not flashbax's vault metadata ({type(error).__name__}: {error})") from None
    names = ["observations", "actions", "rewards", "terminals", "truncations", "infos.state"]
    if task.discrete:
        names.append("infos.legals")
    leaves, missing = {}, []
    for name in names:
        shape, dtype = shapes, dtypes
        for part in name.split("."):
            shape = shape.get(part) if isinstance(shape, dict) else None
            dtype = dtype.get(part) if isinstance(dtype, dict) else None
        if shape is None or dtype is None:
            missing.append(name)
            continue
        try:
            dims, kind = tuple(int(d) for d in literal_eval(shape)), np.dtype(dtype)
        except (ValueError, TypeError, SyntaxError):
            raise OmigaInputError(meta, f"'{name}' is declared with shape {shape!r} and dtype {dtype!r}") from None
        leaves[name] = _Leaf(name, dims[2:], kind)
        if len(dims) < 2 or dims[0] != 1:
            raise OmigaInputError(where, f"'{name}' has shape {list(dims)}; og-marl's vaults hold [1, T, ...] (one "
                                         "stream of rows)")
    if missing:
        raise OmigaInputError(where, f"missing key(s) {missing} of og-marl's vault layout (observations, actions, "
                                     f"rewards, terminals, truncations, infos.state{', infos.legals' if task.discrete else ''})")
    _check_ranks(where, task, leaves)
    return leaves


def _check_ranks(where: Path, task: VaultTask, leaves: dict[str, _Leaf]) -> None:
    """Every per-agent leaf has the same agent count N, and each leaf the rank og-marl's layout gives it."""
    N = leaves["observations"].shape[0] if leaves["observations"].shape else 0
    expected = {"observations": "[N, O]", "rewards": "[N]", "terminals": "[N]", "truncations": "[N]",
                "infos.state": "[S]", "actions": "[N]" if task.discrete else "[N, A]", "infos.legals": "[N, K]"}
    for name, leaf in leaves.items():
        rank = expected[name].count(",") + 1
        agents = name not in ("infos.state",)
        if len(leaf.shape) != rank or (agents and leaf.shape[0] != N) or N == 0:
            raise OmigaInputError(where, f"'{name}' has per-row shape {list(leaf.shape)}, expected {expected[name]} "
                                         f"with N = {N} agents as in 'observations' ({task.key})")
        if leaf.dtype.kind not in "fiub":
            raise OmigaInputError(where, f"'{name}' has dtype {leaf.dtype}, expected numbers")
    if task.discrete and leaves["actions"].dtype.kind not in "iu":
        raise OmigaInputError(where, f"'actions' has dtype {leaves['actions'].dtype}; {task.key} has discrete actions "
                                     "(integer indices)")
    if not task.discrete and leaves["actions"].dtype.kind != "f":
        raise OmigaInputError(where, f"'actions' has dtype {leaves['actions'].dtype}; {task.key} has continuous actions")


def _flashbax_vault(vault: Path, uid: str) -> Any:
    """flashbax's Vault of ``vault/uid`` (its progress message silenced); one line for a vault it cannot open."""
    where = vault / uid
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            from flashbax.vault import Vault
    except ModuleNotFoundError:
        raise OmigaInputError(where, "reading og-marl vaults needs flashbax: pip install 'omiga[og-marl]'") from None
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return Vault(vault_name=vault.name, rel_dir=str(vault.parent.resolve()), vault_uid=uid)
    except (OSError, ValueError, KeyError, TypeError, AssertionError) as error:
        raise OmigaInputError(where, f"flashbax cannot open it ({_short(error)}): an incomplete or damaged vault?") from None


def _short(error: BaseException) -> str:
    """The first line of an error, without tensorstore's spec dump."""
    text = str(error).split(" [tensorstore_spec", 1)[0].strip().splitlines()
    return f"{type(error).__name__}: {text[0][:240]}" if text else type(error).__name__


def _read(vault: Any, where: Path, leaves: dict[str, _Leaf]) -> dict[str, np.ndarray]:
    """Every needed leaf as a numpy array [T, ...] (batch axis dropped), read in chunks of whole percents of the
    vault (flashbax's ``read(percentiles=...)``, at least 1% at a time) on the CPU, so that only one chunk is ever
    held twice."""
    import jax

    T = int(vault.vault_index)
    if T == 0:
        raise OmigaInputError(where, "holds no rows")
    out = {name: np.empty((T, *leaf.shape), leaf.dtype) for name, leaf in leaves.items()}
    total = sum(array.nbytes for array in out.values())
    step = int(np.clip(100 * CHUNK_BYTES // max(total, 1), 1, 100))
    row = 0
    with jax.default_device(jax.devices("cpu")[0]):
        for low in range(0, 100, step):
            try:
                chunk = vault.read(percentiles=(low, min(100, low + step))).experience
                parts = {name: np.asarray(_get(chunk, name))[0] for name in leaves}
            except (OSError, ValueError, KeyError, TypeError) as error:
                raise OmigaInputError(where, f"unreadable vault data ({_short(error)}): an incomplete or damaged "
                                             "vault?") from None
            rows = parts["observations"].shape[0]
            for name, part in parts.items():
                out[name][row:row + rows] = part
            row += rows
    if row != T:  # flashbax's percentile intervals tile the vault; anything else would leave rows unread
        raise OmigaInputError(where, f"flashbax read {row} of its {T} rows")
    return out


def _get(tree: dict[str, Any], name: str) -> Any:
    for part in name.split("."):
        tree = tree[part]
    return tree


# ------------------------------------------------------------------------------------------ converting
def _flags(where: Path, name: str, values: np.ndarray) -> np.ndarray:
    """[T] bool from a per-agent 0/1 leaf [T, N], whose agents must agree (og-marl's wrappers copy one flag)."""
    if not np.isin(values, (0, 1)).all():
        raise OmigaInputError(where, f"'{name}' holds values other than 0 and 1")
    values = values.astype(bool)
    split = values.any(axis=1) != values.all(axis=1)
    if split.any():
        raise OmigaInputError(where, f"'{name}' differ between agents at row {int(np.argmax(split))} (the first of "
                                     f"{int(split.sum())}); og-marl ends an episode for every agent at once")
    return values[:, 0]


def _team_reward(where: Path, rewards: np.ndarray) -> np.ndarray:
    """The team reward [T] from og-marl's per-agent copies [T, N], which must agree."""
    differ = ~np.isclose(rewards, rewards[:, :1], rtol=1e-5, atol=1e-6).all(axis=1)
    if differ.any():
        raise OmigaInputError(where, f"'rewards' differ between agents at row {int(np.argmax(differ))} (the first of "
                                     f"{int(differ.sum())}); omiga stores one team reward")
    return rewards[:, 0].astype(np.float32)


@dataclass
class _Episodes:
    """Which rows are transitions, which rows give each episode's final observation, and how each ended."""

    rows: np.ndarray | slice  # the transitions' rows, in order
    lengths: np.ndarray  # [E]
    final_rows: np.ndarray  # [E]
    terminal: np.ndarray  # [E] bool
    time_limit: np.ndarray  # [E] bool
    flagged_terminal: np.ndarray  # [E] bool: a time-limit end the vault flags terminal (SMAC, multiagent_mujoco)


def _recorded_episodes(where: Path, terminal: np.ndarray, truncated: np.ndarray, limit: int) -> _Episodes:
    """Episodes of og-marl's recorders: every row a transition, an episode ending at its flagged row."""
    T = terminal.shape[0]
    ends = np.flatnonzero(terminal | truncated)
    cut = ends.size == 0 or ends[-1] != T - 1
    if cut:
        ends = np.append(ends, T - 1)
    lengths = ends - np.concatenate([[-1], ends[:-1]])
    _check_limit(where, lengths, limit)
    term, trunc = terminal[ends], truncated[ends]  # both unset at a cut-off end
    at_limit_as_terminal = term & ~trunc & (lengths == limit)
    return _Episodes(rows=slice(0, T), lengths=lengths, final_rows=ends, terminal=term & ~at_limit_as_terminal,
                     time_limit=(trunc & ~term) | at_limit_as_terminal, flagged_terminal=at_limit_as_terminal)


def _omiga_episodes(where: Path, terminal: np.ndarray, truncated: np.ndarray, limit: int) -> _Episodes:
    """Episodes of OMIGA's rows: each episode's flagged row is its closing row (the observation after its last
    step, no transition), as in the paper's HDF5 files (:func:`omiga.data.importers._paper_episodes`)."""
    starts, final_rows, closed = _paper_episodes(terminal | truncated)
    if starts.size == 0:
        raise OmigaInputError(where, "holds no transitions (every row closes an episode)")
    lengths = final_rows - starts
    _check_limit(where, lengths, limit)
    rows = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths) + np.arange(int(lengths.sum()))
    at_limit = lengths == limit
    return _Episodes(rows=rows, lengths=lengths, final_rows=final_rows, terminal=closed & ~at_limit,
                     time_limit=at_limit, flagged_terminal=at_limit & closed)


def _check_limit(where: Path, lengths: np.ndarray, limit: int) -> None:
    if (lengths > limit).any():
        episode = int(np.argmax(lengths > limit))
        raise OmigaInputError(where, f"episode {episode} has {int(lengths[episode])} transitions, more than the "
                                     f"{limit}-step time limit (--episode-limit)")


def _global_view_states(where: Path, obs: np.ndarray) -> np.ndarray:
    """The raw states [T, S] behind OMIGA's per-agent ``zscore(concat(state, one-hot id))`` observations."""
    T, N, O = obs.shape
    if N < 2 or O <= N:
        raise OmigaInputError(where, f"'observations' [{T}, {N}, {O}] cannot hold OMIGA's global views of 2 or more "
                                     "agents (state plus one-hot id)")
    states = np.empty((T, O - N), np.float32)
    step = max(1, CHUNK_BYTES // (8 * N * O))
    for first in range(0, T, step):
        state, is_view, same = _decode_global_views(obs[first:first + step])
        bad = ~(is_view & same)
        if bad.any():
            row, agent = np.argwhere(bad)[0]
            reason = "gives another state than agent 0's" if is_view[row, agent] else "does not end in its own " \
                                                                                        "z-scored one-hot id"
            raise OmigaInputError(where, f"'observations' of agent {int(agent)} at row {first + int(row)} {reason}; "
                                         "expected OMIGA's global view zscore(concat(state, one-hot id)) of one state")
        states[first:first + state.shape[0]] = state
    return states


def _agent_sizes(where: Path, task: VaultTask, obs: np.ndarray, action_width: int,
                 env_sizes: EnvSizes | None) -> tuple[np.ndarray, np.ndarray]:
    """Per-agent observation and action sizes: the adapter's for its own local view (whose zero padding the
    observations must show), else the stored widths (``action_width``: the padded action size, or the number of
    discrete actions)."""
    N, O, A = obs.shape[1], obs.shape[2], action_width
    if not task.local_view:
        return np.full(N, O, np.int64), np.full(N, A, np.int64)
    if env_sizes is None:
        raise OmigaInputError(where, f"{task.key} stores {task.scenario} {task.agent_conf}'s local observations: "
                                     "importing it needs the task's per-agent sizes (env_sizes)")
    obs_sizes, action_sizes = (np.asarray(sizes, np.int64) for sizes in env_sizes(task.scenario, task.agent_conf, 1))
    name = f"{task.scenario} {task.agent_conf}"
    if obs_sizes.size != N or int(obs_sizes.max()) != O or action_sizes.size != N or int(action_sizes.max()) != A:
        raise OmigaInputError(where, f"holds {N} agents with observations of width {O} and actions of width {A}, but "
                                     f"{name} (agent_obsk 1) has observation sizes {obs_sizes.tolist()} and action sizes "
                                     f"{action_sizes.tolist()}: not {task.key}'s data")
    for agent, size in enumerate(obs_sizes):
        if np.any(obs[:, agent, size:]):
            raise OmigaInputError(where, f"'observations' of agent {agent} are nonzero past its {size} entries "
                                         f"({name}'s local view, zero-padded to {O}): not {task.key}'s data")
    return obs_sizes, action_sizes


def import_og_marl_vault(path: str | Path, *, uid: str | None = None, scenario: str | None = None,
                         episode_limit: int | None = None, max_episodes: int | None = None,
                         env_sizes: EnvSizes | None = None) -> MultiAgentDataset:
    """Convert one dataset of an og-marl vault (see the module docstring).

    ``path`` is a ``<scenario>.vlt`` folder (``uid`` picks its dataset, e.g. ``"Good"``) or one of its dataset
    folders; ``scenario`` (``<source>/<env>/<scenario>``) defaults to what the vault's folders say.
    ``episode_limit`` overrides the task's time limit; at most ``max_episodes`` episodes are kept. For vaults of
    the adapter's local view (``og_marl/gymnasium_mamujoco/*``), ``env_sizes(scenario, agent_conf, agent_obsk)``
    gives the task's per-agent observation and action sizes (``omiga datasets import`` passes the MaMuJoCo
    adapter's). Raises OmigaInputError naming the vault on any problem.
    """
    if episode_limit is not None and episode_limit <= 0:
        raise OmigaInputError("--episode-limit", f"must be > 0, got {episode_limit}")
    if max_episodes is not None and max_episodes <= 0:
        raise OmigaInputError("--max-episodes", f"must be > 0, got {max_episodes}")
    vault_dir, uid = locate(path, uid)
    task = resolve_task(vault_dir, scenario)
    limit = task.episode_limit if episode_limit is None else episode_limit
    where = vault_dir / uid
    leaves = _leaf_shapes(where, task)
    vault = _flashbax_vault(vault_dir, uid)
    T = int(vault.vault_index)
    declared = [(describe_array(name, (T, *leaf.shape), leaf.dtype), T * int(np.prod(leaf.shape)) * leaf.dtype.itemsize)
                for name, leaf in leaves.items()]
    # the rows as read, then the dataset built from them (the omiga layout's copies of its transitions and decoded
    # states), and one chunk's working copies
    require_memory(where, declared, 2 * sum(size for _, size in declared) + _CHUNK_WORK * CHUNK_BYTES,
                   action="importing it")
    data = _read(vault, where, leaves)
    for name, array in data.items():
        check_finite(str(where), name, array)

    terminal = _flags(where, "terminals", data["terminals"])
    truncated = _flags(where, "truncations", data["truncations"])
    if task.layout == "omiga":
        episodes = _omiga_episodes(where, terminal, truncated, limit)
    else:
        episodes = _recorded_episodes(where, terminal, truncated, limit)
    if max_episodes is not None and max_episodes < episodes.lengths.size:
        episodes = _first_episodes(episodes, max_episodes)
    rows, final_rows = episodes.rows, episodes.final_rows
    obs = np.asarray(data["observations"], np.float32)
    actions = data["actions"]
    width = data["infos.legals"].shape[2] if task.discrete else actions.shape[2]
    obs_sizes, action_sizes = _agent_sizes(where, task, obs, width, env_sizes)
    state = _global_view_states(where, obs) if task.layout == "omiga" else np.asarray(data["infos.state"], np.float32)
    if task.discrete:
        actions = actions.astype(np.int32)
        legals = data["infos.legals"]
        if not np.isin(legals, (0, 1)).all():
            raise OmigaInputError(where, "'infos.legals' holds values other than 0 and 1")
        avail = legals.astype(bool)
        outside = 0
    else:
        actions = np.asarray(actions, np.float32)
        outside = int(np.count_nonzero(np.abs(actions[rows]) > 1))
        avail = None

    T_out = int(episodes.lengths.sum())
    ends = np.cumsum(episodes.lengths) - 1
    terminal_out, truncated_out = np.zeros(T_out, bool), np.zeros(T_out, bool)
    terminal_out[ends] = episodes.terminal
    truncated_out[ends] = ~episodes.terminal
    omiga_rows = task.layout == "omiga"
    ends_count = episode_ends(episodes.terminal, episodes.time_limit)
    notes = [f"collected with {task.simulator}"]
    if task.no_eval:
        notes.append(f"omiga cannot evaluate in this task: {task.no_eval}; train with --no-eval")
    if not task.discrete:
        notes.append(f"{outside:,} action entries lie outside [-1, 1] (kept as stored; og-marl's baselines clip "
                     "actions to [-1, 1] before training, omiga's adapter clips them to the actuators' range when "
                     "acting)")
    metadata = DatasetMetadata(
        env=task.env, scenario=task.scenario, agent_conf=task.agent_conf,
        obs_mode="global" if omiga_rows else "local", agent_obsk=1 if task.env == "mamujoco" and not omiga_rows else None,
        quality=uid.lower(), episode_limit=limit,
        source=f"imported from og-marl's vault {task.key}.vlt, dataset {uid}",
        extra={"import_format": "og-marl-vault", "episode_ends": ends_count,
               "og_marl": {"vault": task.key, "uid": uid, "rows": T, "simulator": task.simulator,
                           "evaluates": not task.no_eval, "time_limit_ends_flagged_terminal": int(episodes.flagged_terminal.sum()),
                           **({} if task.discrete else {"actions_outside_unit_box": outside}), "notes": notes},
               "final_rows": ("the episode's closing row (the observation after its last step)" if omiga_rows else
                              "the episode's last row repeated: og-marl stores no observation after an episode's "
                              "last step"),
               "state_layout": ("recovered from OMIGA's global views zscore(concat(state, one-hot id))" if omiga_rows
                                else "og-marl's infos.state")},
    )
    dataset = MultiAgentDataset(
        state=state[rows], obs=obs[rows], actions=actions[rows], reward=_team_reward(where, data["rewards"])[rows],
        terminal=terminal_out, truncated=truncated_out, episode_lengths=episodes.lengths.astype(np.int64),
        final_state=state[final_rows], final_obs=obs[final_rows], obs_sizes=obs_sizes, action_sizes=action_sizes,
        metadata=metadata,
        avail=None if avail is None else avail[rows], final_avail=None if avail is None else avail[final_rows],
    )
    dataset.validate(str(where))
    return dataset


def _first_episodes(episodes: _Episodes, count: int) -> _Episodes:
    """The first ``count`` episodes of ``episodes``."""
    kept = int(episodes.lengths[:count].sum())
    rows = episodes.rows[:kept] if isinstance(episodes.rows, np.ndarray) else slice(0, int(episodes.final_rows[count - 1]) + 1)
    return _Episodes(rows=rows, lengths=episodes.lengths[:count], final_rows=episodes.final_rows[:count],
                     terminal=episodes.terminal[:count], time_limit=episodes.time_limit[:count],
                     flagged_terminal=episodes.flagged_terminal[:count])
