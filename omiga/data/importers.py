"""Importers for the paper's own data releases, converted to :class:`~omiga.data.format.MultiAgentDataset`.

Two formats:

``mamujoco-hdf5`` (:func:`import_mamujoco_hdf5`)
    The paper's multi-agent MuJoCo files (e.g. ``Hopper-v2-3x1-medium.hdf5``) with keys ``s``
    [T, N, S] (the same state vector for every agent), ``o`` [T, N, O] (the paper's global view:
    full environment observation plus one-hot agent id, z-scored within the vector), ``a``
    [T, N, A] (unclipped actions), ``r`` [T, 1] and ``d`` [T, 1] or [T]. The paper's loader drops
    rows with ``d = 1`` as samples, takes row t + 1 as the next row of t and masks bootstrapping
    with ``1 - d[t + 1]``; each episode is stored as its transitions followed by one ``d = 1`` row
    holding the episode's final observation. Here every ``d = 1`` row closes an episode and becomes
    its ``final_state`` / ``final_obs``; rows after the last ``d = 1`` row form a last episode
    whose final row is its final observation.

    *One deliberate difference from the paper:* an episode of exactly ``episode_limit``
    transitions ended by the time limit and is marked ``truncated`` (bootstrap from the final
    observation), a shorter one ``terminal``; the paper's code treated time-limit ends as terminal
    too. The trailing episode of a file without a closing ``d = 1`` row is ``truncated`` (end of
    data). Rewards and actions are kept as stored (actions are not clipped).

``smac-torch`` (:func:`import_smac_torch`)
    The SMAC episode files the paper sampled from MADT's release: ``torch.save`` pickles, each
    holding one episode (or a list of episodes); an episode is a list per agent of steps, a step
    the list ``[global_state, obs, action, reward, done, avail_actions]``. Files are read only with
    ``torch.load(..., weights_only=True)`` and an allow-list of the few numpy types such files
    need, so a file holding anything else (e.g. an object whose unpickling runs code) is refused
    without side effects. ``state`` is the agents' global states concatenated (agent 0 first),
    which is what the paper's mixer consumed; ``reward`` is the team reward (the agents' copies
    must agree). The last step's ``final_*`` row repeats its own observation, as the paper's loader
    does, and the last step is ``terminal`` when its ``done`` flags are set, else ``truncated``;
    when ``episode_limit`` is given, an episode of exactly that length is marked ``truncated``
    (SMAC ends episodes at the time limit with ``done`` set).
"""

from __future__ import annotations

import pickle
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy import dtypes
from numpy._core import multiarray

from omiga.data.format import DatasetMetadata, MultiAgentDataset, check_finite, open_hdf5
from omiga.errors import OmigaInputError

FORMATS = ("mamujoco-hdf5", "smac-torch")

_PAPER_NAME = re.compile(r"^(?P<scenario>[A-Za-z0-9]+?)(?P<version>-v\d+)?-(?P<agent_conf>\d+x\d+[a-z]*)"
                         r"-(?P<quality>[a-z]+(?:-[a-z]+)*)$")


# --------------------------------------------------------------------------------------- MaMuJoCo
def parse_paper_name(name: str) -> tuple[str, str, str] | None:
    """``"Hopper-v2-3x1-medium-replay"`` -> ``("Hopper", "3x1", "medium-replay")``; ``None`` if the name does not match."""
    match = _PAPER_NAME.match(name)
    if match is None:
        return None
    return match["scenario"], match["agent_conf"], match["quality"]


def _read_paper_hdf5(path: Path) -> dict[str, np.ndarray]:
    """The ``s``, ``o``, ``a``, ``r``, ``d`` arrays of a paper file, checked for presence, shapes and finiteness."""
    with open_hdf5(path) as f:
        missing = [key for key in "soard" if key not in f]
        if missing:
            raise OmigaInputError(path, f"missing key(s) {missing} of the paper's MuJoCo layout (s, o, a, r, d)")
        try:
            arrays = {key: np.asarray(f[key][()]) for key in "soard"}
        except (OSError, TypeError, ValueError) as error:
            raise OmigaInputError(path, f"unreadable content ({type(error).__name__}: corrupt or truncated file)") from None
    T = arrays["s"].shape[0] if arrays["s"].ndim else 0
    for key in "soa":
        if arrays[key].ndim != 3 or arrays[key].shape[0] != T or arrays[key].shape[1] != arrays["s"].shape[1]:
            raise OmigaInputError(path, f"'{key}' has shape {list(arrays[key].shape)}, expected [T, N, dim] with T, N as in 's'")
    for key in "rd":
        if arrays[key].shape not in ((T,), (T, 1)):
            raise OmigaInputError(path, f"'{key}' has shape {list(arrays[key].shape)}, expected [{T}, 1] or [{T}]")
    if T < 2:
        raise OmigaInputError(path, f"holds {T} row(s); at least one transition and its next row are needed")
    for key in "soard":
        if arrays[key].dtype.kind not in "fiub":
            raise OmigaInputError(path, f"'{key}' has dtype {arrays[key].dtype}, expected numbers")
        check_finite(str(path), key, arrays[key])
    arrays["r"], arrays["d"] = arrays["r"].reshape(T), arrays["d"].reshape(T)
    if not np.isin(arrays["d"], (0, 1)).all():
        raise OmigaInputError(path, "'d' holds values other than 0 and 1")
    return arrays


def _paper_episodes(done: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Episode bounds in the paper's row layout.

    Returns ``(starts, final_rows, closed)``: episode e's transitions are rows
    ``starts[e] .. final_rows[e] - 1``, ``final_rows[e]`` is its final observation, and ``closed[e]``
    says whether that row is flagged ``d = 1`` (only the trailing episode of a file may be open).
    Empty episodes (a ``d = 1`` row right after another, or a single trailing row) hold no
    transition and are left out, as the paper's loader drops them too.
    """
    T = done.shape[0]
    final_rows = np.flatnonzero(done)
    if final_rows.size == 0 or final_rows[-1] != T - 1:
        final_rows = np.append(final_rows, T - 1)
    starts = np.concatenate([[0], final_rows[:-1] + 1])
    keep = final_rows > starts
    return starts[keep], final_rows[keep], done[final_rows[keep]]


def import_mamujoco_hdf5(path: str | Path, *, scenario: str | None = None, agent_conf: str | None = None,
                         quality: str | None = None, episode_limit: int = 1000) -> MultiAgentDataset:
    """Convert one of the paper's multi-agent MuJoCo HDF5 files (see the module docstring).

    ``scenario``, ``agent_conf`` and ``quality`` default to what the file name says when it has the
    paper's form (``Hopper-v2-3x1-medium.hdf5``); otherwise they must be given. Raises
    OmigaInputError naming the file on any problem.
    """
    path = Path(path)
    inferred = parse_paper_name(path.stem)
    given = {"scenario": scenario, "agent_conf": agent_conf, "quality": quality}
    if inferred is not None:
        given = {key: value or guess for (key, value), guess in zip(given.items(), inferred)}
    absent = [f"--{key.replace('_', '-')}" for key, value in given.items() if not value]
    if absent:
        raise OmigaInputError(path, f"cannot tell {', '.join(absent)} from the file name "
                                    "(expected e.g. 'Hopper-v2-3x1-medium.hdf5'); pass them explicitly")
    if episode_limit <= 0:
        raise OmigaInputError("--episode-limit", f"must be > 0, got {episode_limit}")
    raw = _read_paper_hdf5(path)
    s = raw["s"]
    agree = (s == s[:, :1]).all(axis=-1)
    if not agree.all():  # tolerate rounding differences, on the rows that differ only
        agree[~agree] = np.isclose(s[~agree], np.broadcast_to(s[:, :1], s.shape)[~agree], rtol=1e-6, atol=1e-6).all(axis=-1)
    if not agree.all():
        row, agent = np.argwhere(~agree)[0]
        raise OmigaInputError(path, f"'s' differs between agents 0 and {agent} at row {row} "
                                    f"({int((~agree).sum())} agent rows); expected one state copied to every agent")
    starts, final_rows, closed = _paper_episodes(raw["d"].astype(bool))
    if starts.size == 0:
        raise OmigaInputError(path, "holds no transitions (every row is flagged d = 1)")
    lengths = final_rows - starts
    if (lengths > episode_limit).any():
        episode = int(np.argmax(lengths > episode_limit))
        raise OmigaInputError(path, f"episode {episode} has {int(lengths[episode])} transitions, more than "
                                    f"--episode-limit {episode_limit}")
    rows = np.concatenate([np.arange(start, end) for start, end in zip(starts, final_rows)])
    truncated_episode = (lengths == episode_limit) | ~closed
    ends = np.cumsum(lengths) - 1
    terminal = np.zeros(rows.size, bool)
    truncated = np.zeros(rows.size, bool)
    terminal[ends] = ~truncated_episode
    truncated[ends] = truncated_episode
    N, O, A = raw["o"].shape[1], raw["o"].shape[2], raw["a"].shape[2]
    name = f"{given['scenario']}-{given['agent_conf']}-{given['quality']}"
    metadata = DatasetMetadata(
        env="mamujoco", scenario=given["scenario"], agent_conf=given["agent_conf"], obs_mode="global",
        agent_obsk=None, quality=given["quality"], episode_limit=episode_limit,
        source=f"imported from the paper's MuJoCo file {path.name}",
        extra={"import_format": "mamujoco-hdf5", "paper_dataset": name,
               "time_limit_ends": "truncated (the paper treated them as terminal)"},
    )
    f32 = np.float32
    dataset = MultiAgentDataset(
        state=s[rows, 0].astype(f32, copy=False), obs=raw["o"][rows].astype(f32, copy=False),
        actions=raw["a"][rows].astype(f32, copy=False), reward=raw["r"][rows].astype(f32, copy=False),
        terminal=terminal, truncated=truncated, episode_lengths=lengths.astype(np.int64),
        final_state=s[final_rows, 0].astype(f32, copy=False), final_obs=raw["o"][final_rows].astype(f32, copy=False),
        obs_sizes=np.full(N, O, np.int64), action_sizes=np.full(N, A, np.int64), metadata=metadata,
    )
    dataset.validate(str(path))
    return dataset


# ------------------------------------------------------------------------------------------- SMAC
def _safe_numpy_globals() -> list[Any]:
    """The allow-list for the weights-only unpickler: numpy arrays, scalars and numeric dtypes only.

    Files written under numpy 1.x name the reconstructors ``numpy.core.multiarray.*``; numpy 2 moved
    them to ``numpy._core.multiarray``; both names map to the same functions.
    """
    allowed: list[Any] = [np.ndarray, np.dtype]
    for function in (multiarray._reconstruct, multiarray.scalar):
        allowed += [function, (function, f"numpy.core.multiarray.{function.__name__}")]
    allowed += [getattr(dtypes, name) for name in (
        "BoolDType", "Int8DType", "Int16DType", "Int32DType", "Int64DType", "UInt8DType", "UInt16DType",
        "UInt32DType", "UInt64DType", "Float16DType", "Float32DType", "Float64DType", "LongDType", "ULongDType",
        "LongLongDType", "ULongLongDType")]
    return allowed


def _weights_only_reason(error: Exception) -> str:
    """The weights-only unpickler's one-line reason (e.g. ``Unsupported global: GLOBAL posix.system``)."""
    text = str(error)
    marker = "WeightsUnpickler error:"
    if marker in text:
        text = text.split(marker, 1)[1]
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[0][:200] if lines else type(error).__name__


def _torch_load(path: Path) -> Any:
    """Unpickle a torch file with the weights-only loader and the numpy allow-list; never runs code from the file."""
    try:
        import torch
    except ModuleNotFoundError:
        raise OmigaInputError(path, "reading SMAC torch files needs PyTorch: pip install 'omiga[torch]'") from None
    try:
        with warnings.catch_warnings(), torch.serialization.safe_globals(_safe_numpy_globals()):
            warnings.simplefilter("ignore")
            return torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as error:
        raise OmigaInputError(path, f"the weights-only loader refused it ({_weights_only_reason(error)}); omiga "
                                    "refuses to unpickle arbitrary objects, only numpy arrays, numbers and lists") from None
    except (RuntimeError, EOFError, OSError, ValueError) as error:
        raise OmigaInputError(path, f"not a readable torch file ({type(error).__name__}: corrupt or truncated)") from None


def _is_vector(item: Any) -> bool:
    """Whether ``item`` is a flat numeric vector: a 1-D numpy array or a list of numbers."""
    if isinstance(item, np.ndarray):
        return item.ndim == 1 and item.dtype.kind in "fiub"
    return isinstance(item, (list, tuple)) and all(isinstance(v, (int, float, np.number)) for v in item)


def _is_step(item: Any) -> bool:
    """Whether ``item`` looks like one step ``[global_state, obs, action, reward, done, avail]``."""
    return isinstance(item, (list, tuple)) and len(item) == 6 and _is_vector(item[0])


def _episodes_in(content: Any, path: Path) -> list[list[list[Any]]]:
    """The episodes a file holds: one episode (list of agents' step lists) or a list of them."""
    try:
        if _is_step(content[0][0]):
            return [content]
        if _is_step(content[0][0][0]):
            return list(content)
    except (TypeError, IndexError, KeyError):
        pass
    raise OmigaInputError(path, "not the SMAC episode layout (per episode a list per agent of steps "
                                "[global_state, obs, action, reward, done, avail_actions])")


@dataclass
class _Episode:
    """One SMAC episode as arrays: state [L, N*G], obs [L, N, O], actions [L, N], avail [L, N, K], reward [L]."""

    state: np.ndarray
    obs: np.ndarray
    actions: np.ndarray
    avail: np.ndarray
    reward: np.ndarray
    done: bool


def _convert_episode(episode: list[list[Any]], where: str) -> _Episode | None:
    """Stack one episode's per-agent steps; ``None`` when the agents' trajectories differ in length (skipped, as in the paper)."""
    length = len(episode[0])
    if length == 0 or any(len(trajectory) != length for trajectory in episode):
        return None

    def field(index: int, dtype: type) -> np.ndarray:
        try:
            return np.asarray([[np.asarray(step[index], dtype=dtype).reshape(-1) for step in trajectory]
                               for trajectory in episode]).swapaxes(0, 1)
        except (TypeError, ValueError):
            names = ("global_state", "obs", "action", "reward", "done", "avail_actions")
            raise OmigaInputError(where, f"'{names[index]}' of the steps is not a numeric array of one size") from None

    state, obs, actions, reward, done, avail = (field(i, dtype) for i, dtype in
                                                enumerate((np.float32, np.float32, np.float64, np.float32, bool, np.float32)))
    if actions.shape[-1] != 1 or (actions != np.round(actions)).any():
        raise OmigaInputError(where, "'action' must be one action index per agent and step")
    if reward.shape[-1] != 1 or not np.allclose(reward, reward[:, :1]):
        raise OmigaInputError(where, "'reward' must be one team reward, the same for every agent")
    if not np.isin(avail, (0, 1)).all():
        raise OmigaInputError(where, "'avail_actions' holds values other than 0 and 1")
    return _Episode(state=state.reshape(length, -1), obs=obs, actions=actions[..., 0].astype(np.int32),
                    avail=avail.astype(bool), reward=reward[:, 0, 0], done=bool(done[-1].all()))


def _smac_files(path: Path) -> list[Path]:
    """``path`` itself, or the files of the directory ``path`` in sorted order."""
    if path.is_file():
        return [path]
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
        if not files:
            raise OmigaInputError(path, "directory holds no episode files")
        return files
    raise OmigaInputError(path, "no such file or directory")


def import_smac_torch(path: str | Path, *, scenario: str, quality: str = "", episode_limit: int | None = None,
                      max_episodes: int | None = None) -> MultiAgentDataset:
    """Convert MADT-style SMAC episode files (a file or a directory of them, see the module docstring).

    Episodes are read in sorted file order, at most ``max_episodes`` of them. Episodes whose agents'
    trajectories differ in length are skipped, as the paper's loader does; their count is kept in
    ``metadata.extra["skipped_episodes"]``.
    """
    path = Path(path)
    if not scenario:
        raise OmigaInputError("--scenario", "the SMAC map name is required (e.g. 5m_vs_6m)")
    if max_episodes is not None and max_episodes <= 0:
        raise OmigaInputError("--max-episodes", f"must be > 0, got {max_episodes}")
    if episode_limit is not None and episode_limit <= 0:
        raise OmigaInputError("--episode-limit", f"must be > 0, got {episode_limit}")
    episodes: list[_Episode] = []
    skipped = 0
    for file in _smac_files(path):
        for index, raw in enumerate(_episodes_in(_torch_load(file), file)):
            episode = _convert_episode(raw, f"{file} (episode {index})")
            if episode is None:
                skipped += 1
                continue
            if episodes and (episode.obs.shape[1:] != episodes[0].obs.shape[1:]
                             or episode.state.shape[1:] != episodes[0].state.shape[1:]
                             or episode.avail.shape[1:] != episodes[0].avail.shape[1:]):
                raise OmigaInputError(f"{file} (episode {index})", "agent, observation, state or action sizes differ from the first episode")
            episodes.append(episode)
            if max_episodes is not None and len(episodes) == max_episodes:
                break
        if max_episodes is not None and len(episodes) == max_episodes:
            break
    if not episodes:
        raise OmigaInputError(path, f"holds no usable episode ({skipped} skipped: agents' trajectories differ in length)")
    lengths = np.array([e.reward.shape[0] for e in episodes], np.int64)
    if episode_limit is not None and (lengths > episode_limit).any():
        raise OmigaInputError(path, f"an episode has {int(lengths.max())} steps, more than --episode-limit {episode_limit}")
    timed_out = lengths == episode_limit if episode_limit is not None else np.zeros(lengths.size, bool)
    ends = np.cumsum(lengths) - 1
    terminal = np.zeros(int(lengths.sum()), bool)
    truncated = np.zeros(int(lengths.sum()), bool)
    terminal[ends] = [e.done and not late for e, late in zip(episodes, timed_out)]
    truncated[ends] = ~terminal[ends]
    N, O, K = episodes[0].obs.shape[1], episodes[0].obs.shape[2], episodes[0].avail.shape[2]
    metadata = DatasetMetadata(
        env="smac", scenario=scenario, agent_conf="", obs_mode="local", agent_obsk=None, quality=quality,
        episode_limit=episode_limit if episode_limit is not None else int(lengths.max()),
        source=f"imported from the paper's SMAC torch episode files {path.name}",
        extra={"import_format": "smac-torch", "skipped_episodes": skipped,
               "state_layout": f"the {N} agents' global states concatenated, {episodes[0].state.shape[1] // N} each"},
    )
    dataset = MultiAgentDataset(
        state=np.concatenate([e.state for e in episodes]), obs=np.concatenate([e.obs for e in episodes]),
        actions=np.concatenate([e.actions for e in episodes]), reward=np.concatenate([e.reward for e in episodes]),
        terminal=terminal, truncated=truncated, episode_lengths=lengths,
        final_state=np.stack([e.state[-1] for e in episodes]), final_obs=np.stack([e.obs[-1] for e in episodes]),
        obs_sizes=np.full(N, O, np.int64), action_sizes=np.full(N, K, np.int64), metadata=metadata,
        avail=np.concatenate([e.avail for e in episodes]), final_avail=np.stack([e.avail[-1] for e in episodes]),
    )
    dataset.validate(str(path))
    return dataset
