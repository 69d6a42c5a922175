"""Importers for the paper's own data releases, converted to :class:`~omiga.data.format.MultiAgentDataset`.

Two formats here, and a third, ``og-marl-vault`` (og-marl's flashbax Vaults, OMIGA's datasets among them), in
:mod:`omiga.data.og_marl`:

``mamujoco-hdf5`` (:func:`import_mamujoco_hdf5`)
    The paper's multi-agent MuJoCo files (e.g. ``Hopper-v2-3x1-medium.hdf5``) with keys ``s``
    [T, N, D] (the state, see below), ``o`` [T, N, O] (the paper's global view: full environment
    observation plus one-hot agent id, z-scored within the vector), ``a`` [T, N, A] (unclipped
    actions), ``r`` [T, 1] and ``d`` [T, 1] or [T]. The paper's loader drops rows with ``d = 1`` as
    samples, takes row t + 1 as the next row of t and masks bootstrapping with ``1 - d[t + 1]``;
    each episode is stored as its transitions followed by one ``d = 1`` row holding the episode's
    final observation. Here every ``d = 1`` row closes an episode and becomes its ``final_state`` /
    ``final_obs``; rows after the last ``d = 1`` row form a last episode whose final row is its
    final observation. ``o`` is kept as stored (``obs_mode`` ``"global"``).

    ``s`` comes in one of two layouts, told apart by its row 0, and the stored ``state`` is always
    the raw state:

    - *one state copied to every agent*: ``s[t, i]`` is the same raw state for every agent i
      (D = S), stored as it is;
    - *the paper's per-agent global view*, as its MaMuJoCo wrapper's ``get_state`` writes it:
      ``s[t, i] = zscore(concat(state, one-hot id of i))`` (D = S + N), which differs between
      agents and equals ``o``. Its id entries are known (0, and 1 at position S + i), which gives
      the vector's standard deviation and mean, so the raw state is recovered exactly from any
      agent's row; every agent's row must give the same state within float tolerance. The layout
      is detected when, in row 0, every agent's row ends in its own z-scored one-hot id. With a
      single agent the raw state cannot be recovered (the one id entry fixes only a relation
      between mean and standard deviation): a one-agent file whose every row of ``s`` is z-scored
      is refused.

    Before reading any data the importer compares the memory the import needs with the memory
    available (:mod:`omiga.data.memory`), judged from the sizes the file's header declares, and it
    reads the file in chunks of rows (:data:`CHUNK_BYTES`), building the output as it goes: the
    input holds a state per agent and may be much larger than the output, whose size (plus a chunk)
    is what must fit.

    *One deliberate difference from the paper:* an episode of exactly ``episode_limit``
    transitions ended by the time limit and is marked ``truncated`` (bootstrap from the final
    observation), a shorter one ``terminal``; the paper's code treated time-limit ends as terminal
    too. The trailing episode of a file without a closing ``d = 1`` row is ``truncated`` (end of
    data). ``metadata.extra["episode_ends"]`` counts the three kinds of end (:func:`episode_ends`), and
    ``omiga datasets import`` prints them. Rewards and actions are kept as stored (actions are not clipped).

    The paper recorded a 1000-step episode as 1001 rows: 1000 transitions, then the ``d = 1`` row with
    the observation after the last step. That is an episode of exactly ``episode_limit`` transitions,
    so it imports as truncated.

``smac-torch`` (:func:`import_smac_torch`)
    The SMAC episode files the paper sampled from MADT's release: ``torch.save`` pickles, each
    holding one episode (or a list of episodes); an episode is a list per agent of steps, a step
    the list ``[global_state, obs, action, reward, done, avail_actions]``. Files are read only with
    ``torch.load(..., weights_only=True)`` and an allow-list of the few numpy types such files
    need, so a file holding anything else (e.g. an object whose unpickling runs code) is refused
    without side effects. Before unpickling, the uncompressed sizes the file's zip members declare
    are compared with the memory available. ``state`` is the agents' global states concatenated
    (agent 0 first), which is what the paper's mixer consumed; ``reward`` is the team reward (the
    agents' copies must agree). The last step's ``final_*`` row repeats its own observation, as the
    paper's loader does, and the last step is ``terminal`` when its ``done`` flags are set, else
    ``truncated``; when ``episode_limit`` is given, an episode of exactly that length is marked
    ``truncated`` (SMAC ends episodes at the time limit with ``done`` set).
"""

from __future__ import annotations

import pickle
import re
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy import dtypes
from numpy._core import multiarray

from omiga.data.format import DatasetMetadata, MultiAgentDataset, check_finite, count_nonfinite, open_hdf5
from omiga.data.memory import describe_array, format_bytes, require_memory
from omiga.errors import OmigaInputError

FORMATS = ("mamujoco-hdf5", "smac-torch", "og-marl-vault")

CHUNK_BYTES = 8 << 20  # bytes of the paper's s, o, a, r read at a time
_CHUNK_WORK = 12  # peak memory of a chunk in multiples of its size (float64 working copies while decoding 's')
_BOOKKEEPING_PER_ROW = 24  # bytes per file row: the done flags and the episode bounds (int64 arrays)
_DECODE_TOLERANCE = 1e-4  # of the row's sd times (1 + |value|); float32 rounding moves it < 3e-6 at Ant's size
_ZSCORE_TOLERANCE = 1e-4  # how close a row's mean and std must be to 0 and 1 to count as z-scored
_UNPICKLE_FACTOR = 3  # memory per byte of pickle: the unpickled objects, their arrays and the joined dataset

_PAPER_NAME = re.compile(r"^(?P<scenario>[A-Za-z0-9]+?)(?P<version>-v\d+)?-(?P<agent_conf>\d+x\d+[a-z]*)"
                         r"-(?P<quality>[a-z]+(?:-[a-z]+)*)$")


def episode_ends(terminal: np.ndarray, time_limit: np.ndarray) -> dict[str, int]:
    """How many episodes ended terminal, at the time limit (truncated), and cut off before either (truncated: the
    data stopped), from per-episode flags."""
    return {"terminal": int(terminal.sum()), "time_limit": int(time_limit.sum()),
            "cut_off": int((~terminal & ~time_limit).sum())}


# --------------------------------------------------------------------------------------- MaMuJoCo
def parse_paper_name(name: str) -> tuple[str, str, str] | None:
    """``"Hopper-v2-3x1-medium-replay"`` -> ``("Hopper", "3x1", "medium-replay")``; ``None`` if the name does not match."""
    match = _PAPER_NAME.match(name)
    if match is None:
        return None
    return match["scenario"], match["agent_conf"], match["quality"]


def _paper_datasets(f: h5py.File, path: Path) -> dict[str, h5py.Dataset]:
    """The ``s``, ``o``, ``a``, ``r``, ``d`` datasets of a paper file, shapes and dtypes checked from the header alone."""
    missing = [key for key in "soard" if key not in f]
    if missing:
        raise OmigaInputError(path, f"missing key(s) {missing} of the paper's MuJoCo layout (s, o, a, r, d)")
    data = {key: f[key] for key in "soard"}
    not_arrays = [key for key, item in data.items() if not isinstance(item, h5py.Dataset)]
    if not_arrays:
        raise OmigaInputError(path, f"{not_arrays} are groups, not datasets")
    shapes = {key: tuple(item.shape or ()) for key, item in data.items()}
    T = shapes["s"][0] if shapes["s"] else 0
    N = shapes["s"][1] if len(shapes["s"]) > 1 else 0
    for key in "soa":
        if len(shapes[key]) != 3 or shapes[key][:2] != (T, N):
            raise OmigaInputError(path, f"'{key}' has shape {list(shapes[key])}, expected [T, N, dim] with T, N as in 's'")
    for key in "rd":
        if shapes[key] not in ((T,), (T, 1)):
            raise OmigaInputError(path, f"'{key}' has shape {list(shapes[key])}, expected [{T}, 1] or [{T}]")
    if T < 2:
        raise OmigaInputError(path, f"holds {T} row(s); at least one transition and its next row are needed")
    for key, item in data.items():
        if item.dtype.kind not in "fiub":
            raise OmigaInputError(path, f"'{key}' has dtype {item.dtype}, expected numbers")
    return data


def _read_rows(path: Path, dataset: h5py.Dataset, start: int, stop: int) -> np.ndarray:
    """Rows ``start .. stop - 1`` of ``dataset``; OmigaInputError naming the file if they cannot be read."""
    try:
        return np.asarray(dataset[start:stop])
    except (OSError, TypeError, ValueError) as error:
        raise OmigaInputError(path, f"unreadable content ({type(error).__name__}: corrupt or truncated file)") from None


def _require_paper_memory(path: Path, data: dict[str, h5py.Dataset], chunk_rows: int) -> None:
    """Refuse a file whose import would not fit in memory, judged from its header before anything is read.

    The paper's ``s`` holds a copy of the state per agent, so the input can be much larger than the
    output; it is read in chunks of ``chunk_rows`` rows, and what must fit is the output (every file
    row becomes at most one transition or one episode's final row), the done flags with the episode
    bounds, and one chunk with its working copies.
    """
    T, N, D = data["s"].shape
    O, A = data["o"].shape[2], data["a"].shape[2]
    output_row = 4 * (D + N * O + N * A + 1) + 2  # float32 state, obs, actions, reward; two flags
    chunk = chunk_rows * sum(data[key].nbytes // T for key in "soar")
    needed = T * (output_row + _BOOKKEEPING_PER_ROW) + data["d"].nbytes + _CHUNK_WORK * chunk
    require_memory(path, [(describe_array(key, item.shape, item.dtype), item.nbytes) for key, item in data.items()],
                   needed, action="importing it")


def _decode_global_views(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undo the paper's per-agent ``zscore(concat(state, one-hot id))`` on ``s`` [n, N, S + N] (N >= 2).

    In agent i's row the id entries are 0 except a 1 at i; an entry that is 0 (at j != i) and the 1
    give the row's standard deviation, ``sd = 1 / (z[S + i] - z[S + j])``, and mean,
    ``m = -z[S + j] * sd``, so ``x = z * sd + m`` is the vector before z-scoring. Returns agent 0's
    raw states [n, S] (float64), whether each agent's row decodes to its one-hot id [n, N], and
    whether it gives agent 0's state [n, N], both within float tolerance.
    """
    N, S = s.shape[1], s.shape[2] - s.shape[1]
    z = s.astype(np.float64)
    agents = np.arange(N)
    one = z[:, agents, S + agents]
    zero = z[:, agents, S + np.where(agents == 0, 1, 0)]  # an id entry that is 0 in agent i's row
    with np.errstate(all="ignore"):  # rows that are no such vector give inf/NaN here and fail the checks
        sd = 1.0 / (one - zero)
        x = (z - zero[..., None]) * sd[..., None]
        # Rounding of the stored z-scores moves a decoded entry by about eps * |z| * sd * (1 + |x|).
        tolerance = _DECODE_TOLERANCE * sd[..., None] * (1 + np.abs(x))
        is_view = (sd > 0) & (np.abs(x[..., S:] - np.eye(N)) <= tolerance[..., S:]).all(axis=-1)
        same = (np.abs(x[..., :S] - x[:, :1, :S]) <= tolerance[..., :S]).all(axis=-1)
    return x[:, 0, :S], is_view, same


def _looks_zscored(state: np.ndarray) -> np.ndarray:
    """[n] whether each row of ``state`` [n, D] has mean 0 and standard deviation 1, as a z-scored vector has."""
    state = state.astype(np.float64)
    return (np.abs(state.mean(axis=-1)) <= _ZSCORE_TOLERANCE) & (np.abs(state.std(axis=-1) - 1) <= _ZSCORE_TOLERANCE)


@dataclass
class _StateLayout:
    """How a paper file stores ``s`` (see the module docstring), and the first rows that break that layout."""

    per_agent: bool
    zscored_single: bool = False  # one agent: every row so far looks z-scored
    bad_rows: int = 0
    first_bad: tuple[int, int, bool] | None = None  # (row, agent, whether that row decodes to its one-hot id)

    @classmethod
    def detect(cls, first_row: np.ndarray) -> _StateLayout:
        """The layout from row 0 of ``s`` [N, D]: per-agent when every agent's row decodes to its own one-hot id."""
        N, D = first_row.shape
        return cls(per_agent=N >= 2 and D > N and bool(_decode_global_views(first_row[None])[1].all()),
                   zscored_single=N == 1 and D > 1)

    def states(self, s: np.ndarray, first: int) -> np.ndarray:
        """The raw states [n, S] of the chunk ``s`` [n, N, D] that starts at file row ``first``.

        Records the rows that break the layout, for :meth:`check`.
        """
        if self.per_agent:
            state, is_view, same = _decode_global_views(s)
            good = is_view & same
        else:
            state, is_view = s[:, 0], np.ones(s.shape[:2], bool)
            good = (s == s[:, :1]).all(axis=-1)
            if not good.all():  # tolerate rounding differences, on the rows that differ only
                good[~good] = np.isclose(s[~good], np.broadcast_to(s[:, :1], s.shape)[~good], rtol=1e-6, atol=1e-6).all(axis=-1)
            if self.zscored_single:
                self.zscored_single = bool(_looks_zscored(state).all())
        if not good.all():
            if self.first_bad is None:
                row, agent = np.argwhere(~good)[0]
                self.first_bad = (first + int(row), int(agent), bool(is_view[row, agent]))
            self.bad_rows += int((~good).sum())
        return state

    def check(self, path: Path) -> None:
        """Raise OmigaInputError naming the file and the first row that breaks the layout."""
        if self.first_bad is not None:
            row, agent, has_id = self.first_bad
            if self.per_agent:
                reason = "gives another state than agent 0's" if has_id else "does not end in its own z-scored one-hot id"
                raise OmigaInputError(path, f"'s' of agent {agent} at row {row} {reason} ({self.bad_rows} agent rows); "
                                            "expected every agent's row to be zscore(concat(state, one-hot id)) of "
                                            "the same state, as the paper's wrapper writes it (layout found in row 0)")
            raise OmigaInputError(path, f"'s' differs between agents 0 and {agent} at row {row} ({self.bad_rows} agent "
                                        "rows); expected one state copied to every agent, or the paper's per-agent "
                                        "zscore(concat(state, one-hot id))")
        if self.zscored_single:
            raise OmigaInputError(path, "every row of 's' has mean 0 and standard deviation 1, as the paper's "
                                        "zscore(state, one-hot id) of a single agent: its raw state cannot be recovered "
                                        "(the one id entry gives only 1 = mean + sd * z[id], not the mean and sd)")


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
                         quality: str | None = None, episode_limit: int = 1000,
                         chunk_rows: int | None = None) -> MultiAgentDataset:
    """Convert one of the paper's multi-agent MuJoCo HDF5 files (see the module docstring).

    ``scenario``, ``agent_conf`` and ``quality`` default to what the file name says when it has the
    paper's form (``Hopper-v2-3x1-medium.hdf5``); otherwise they must be given. The file is read
    ``chunk_rows`` rows at a time (default: as many as fill :data:`CHUNK_BYTES`). Raises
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
    if chunk_rows is not None and chunk_rows <= 0:
        raise OmigaInputError("chunk_rows", f"must be > 0, got {chunk_rows}")
    with open_hdf5(path) as f:
        data = _paper_datasets(f, path)
        T, N, D = data["s"].shape
        O, A = data["o"].shape[2], data["a"].shape[2]
        chunk_rows = min(T, chunk_rows or max(1, CHUNK_BYTES // sum(data[key].nbytes // T for key in "soar")))
        _require_paper_memory(path, data, chunk_rows)

        done = _read_rows(path, data["d"], 0, T).reshape(T)
        check_finite(str(path), "d", done)
        if not np.isin(done, (0, 1)).all():
            raise OmigaInputError(path, "'d' holds values other than 0 and 1")
        done = done.astype(bool)
        starts, final_rows, closed = _paper_episodes(done)
        if starts.size == 0:
            raise OmigaInputError(path, "holds no transitions (every row is flagged d = 1)")
        lengths = final_rows - starts
        if (lengths > episode_limit).any():
            episode = int(np.argmax(lengths > episode_limit))
            raise OmigaInputError(path, f"episode {episode} has {int(lengths[episode])} transitions, more than "
                                        f"--episode-limit {episode_limit}")

        layout = _StateLayout.detect(_read_rows(path, data["s"], 0, 1)[0])
        S = D - N if layout.per_agent else D
        R, E = int(lengths.sum()), int(final_rows.size)
        f32 = np.float32
        state, obs = np.empty((R, S), f32), np.empty((R, N, O), f32)
        actions, reward = np.empty((R, N, A), f32), np.empty(R, f32)
        final_state, final_obs = np.empty((E, S), f32), np.empty((E, N, O), f32)
        nonfinite: dict[str, list[Any]] = {}  # key -> [count, first index], reported after the whole file is read
        written = 0
        for first in range(0, T, chunk_rows):
            last = min(T, first + chunk_rows)
            chunk = {key: _read_rows(path, data[key], first, last) for key in "soar"}
            for key, array in chunk.items():
                count, index = count_nonfinite(array)
                if count:
                    nonfinite.setdefault(key, [0, [first + index[0], *index[1:]]])[0] += count
            chunk_state = layout.states(chunk["s"], first)
            # The paper's samples: rows with d = 0, except the file's last row (it has no next row).
            sample = ~done[first:last]
            if last == T:
                sample[-1] = False
            end = written + int(sample.sum())
            state[written:end], obs[written:end] = chunk_state[sample], chunk["o"][sample]
            actions[written:end], reward[written:end] = chunk["a"][sample], chunk["r"].reshape(-1)[sample]
            written = end
            e0, e1 = np.searchsorted(final_rows, (first, last))
            in_chunk = final_rows[e0:e1] - first
            final_state[e0:e1], final_obs[e0:e1] = chunk_state[in_chunk], chunk["o"][in_chunk]
    for key in "soar":
        if key in nonfinite:
            count, index = nonfinite[key]
            raise OmigaInputError(path, f"'{key}' contains {count} NaN/inf values (first at index {index})")
    layout.check(path)

    at_limit = lengths == episode_limit
    truncated_episode = at_limit | ~closed
    ends = np.cumsum(lengths) - 1
    terminal = np.zeros(R, bool)
    truncated = np.zeros(R, bool)
    terminal[ends] = ~truncated_episode
    truncated[ends] = truncated_episode
    name = f"{given['scenario']}-{given['agent_conf']}-{given['quality']}"
    metadata = DatasetMetadata(
        env="mamujoco", scenario=given["scenario"], agent_conf=given["agent_conf"], obs_mode="global",
        agent_obsk=None, quality=given["quality"], episode_limit=episode_limit,
        source=f"imported from the paper's MuJoCo file {path.name}",
        extra={"import_format": "mamujoco-hdf5", "paper_dataset": name,
               "time_limit_ends": "truncated (the paper treated them as terminal)",
               "episode_ends": episode_ends(~truncated_episode, at_limit),
               "state_layout": ("per agent, zscore(state, one-hot id); the raw state recovered" if layout.per_agent
                                else "one state copied to every agent")},
    )
    dataset = MultiAgentDataset(
        state=state, obs=obs, actions=actions, reward=reward, terminal=terminal, truncated=truncated,
        episode_lengths=lengths.astype(np.int64), final_state=final_state, final_obs=final_obs,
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


def _torch_declared(path: Path) -> list[tuple[str, int]]:
    """(description, bytes) of what a torch file declares it holds, without reading its content.

    For ``torch.save``'s zip format these are the members' uncompressed sizes; a file that is no zip
    (a plain or legacy pickle) declares its own size.
    """
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as archive:
                return [(f"'{info.filename}' {format_bytes(info.file_size)}", info.file_size)
                        for info in archive.infolist()]
        except (zipfile.BadZipFile, OSError):
            pass  # a damaged archive: torch.load refuses it with its own error
    size = path.stat().st_size
    return [(f"'{path.name}' {format_bytes(size)}", size)]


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

    @property
    def nbytes(self) -> int:
        """Bytes held by the episode's arrays."""
        return sum(array.nbytes for array in (self.state, self.obs, self.actions, self.avail, self.reward))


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
    held = 0  # bytes of the episodes converted so far, which the final concatenation copies once more
    for file in _smac_files(path):
        declared = _torch_declared(file)
        require_memory(file, declared, _UNPICKLE_FACTOR * sum(size for _, size in declared) + held,
                       what="uncompressed content", action="unpickling it")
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
            held += episode.nbytes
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
               "episode_ends": episode_ends(terminal[ends], timed_out),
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
