"""The omiga multi-agent dataset: one in-memory type and one HDF5 layout.

Layout (format version 1). T transitions stored episode after episode, E episodes, N agents:

=================  ===============  =====================================================================
HDF5 dataset       shape / dtype    meaning
=================  ===============  =====================================================================
``state``          [T, S] f32       global state before each transition (the raw environment state)
``obs``            [T, N, O] f32    per-agent observations, zero-padded to O = max(obs_sizes)
``actions``        [T, N, A] f32    continuous actions (zero-padded to A = max(action_sizes)), or
                   [T, N] i32       discrete action indices
``avail``          [T, N, K] bool   optional available-action mask (discrete tasks)
``reward``         [T] f32          team reward
``terminal``       [T] bool         the transition reached a true terminal state: do not bootstrap
``truncated``      [T] bool         the episode was cut here (time limit / end of data): bootstrap
``episode_lengths`` [E] i64         transitions per episode; sums to T
``final_state``    [E, S] f32       state after the last transition of each episode
``final_obs``      [E, N, O] f32    observations after the last transition of each episode
``final_avail``    [E, N, K] bool   optional, mask after the last transition
``obs_sizes``      [N] i64          true observation size of each agent
``action_sizes``   [N] i64          true action size of each agent (continuous) or number of actions
=================  ===============  =====================================================================

Root attributes hold the metadata as JSON (``metadata``), the ``format_version`` and a
``checksum`` (SHA-256 over every array's name, dtype, shape and bytes), so a changed or
damaged file is detected on load. Next observations are never copied: the next row of
transition t is row t + 1 inside its episode, and the episode's ``final_*`` row after its end.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from omiga.errors import OmigaInputError

FORMAT_VERSION = 1

_REQUIRED = ("state", "obs", "actions", "reward", "terminal", "truncated", "episode_lengths",
             "final_state", "final_obs", "obs_sizes", "action_sizes")
_OPTIONAL = ("avail", "final_avail")


@dataclass
class DatasetMetadata:
    """What a dataset is: where it came from and how to read its observations.

    Attributes:
        env: environment family, ``"mamujoco"``, ``"smax"`` or ``"smac"``.
        scenario: task name inside the family, e.g. ``"Hopper"`` or ``"5m_vs_6m"``.
        agent_conf: agent layout, e.g. ``"3x1"`` (MaMuJoCo) or ``""``.
        obs_mode: what ``obs`` holds: ``"local"`` (each agent's partial view) or ``"global"``
            (already the paper's global view, as in imported paper files).
        agent_obsk: MaMuJoCo observation depth of the local view (``None`` if not MaMuJoCo).
        quality: quality label, e.g. ``"medium"`` or ``"expert"``.
        episode_limit: maximum episode length of the environment.
        source: how the data was made (behaviour algorithm and checkpoint, or imported file).
        extra: free-form JSON-serialisable details.
    """

    env: str
    scenario: str
    agent_conf: str = ""
    obs_mode: str = "local"
    agent_obsk: int | None = 1
    quality: str = ""
    episode_limit: int = 1000
    source: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class MultiAgentDataset:
    """A multi-agent offline dataset held in memory as numpy arrays (see the module docstring)."""

    state: np.ndarray
    obs: np.ndarray
    actions: np.ndarray
    reward: np.ndarray
    terminal: np.ndarray
    truncated: np.ndarray
    episode_lengths: np.ndarray
    final_state: np.ndarray
    final_obs: np.ndarray
    obs_sizes: np.ndarray
    action_sizes: np.ndarray
    metadata: DatasetMetadata
    avail: np.ndarray | None = None
    final_avail: np.ndarray | None = None

    # ----------------------------------------------------------------- shapes
    @property
    def num_transitions(self) -> int:
        return int(self.reward.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_lengths.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.obs.shape[1])

    @property
    def discrete(self) -> bool:
        return self.actions.ndim == 2

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.episode_lengths)[:-1]]).astype(np.int64)

    def episode_returns(self) -> np.ndarray:
        """Undiscounted team return of every episode, [E] float64."""
        return np.add.reduceat(self.reward.astype(np.float64), self.episode_starts) if self.num_episodes else np.zeros(0)

    def return_stats(self) -> dict[str, float]:
        returns = self.episode_returns()
        return {"mean": float(returns.mean()), "std": float(returns.std()),
                "min": float(returns.min()), "max": float(returns.max())}

    def arrays(self) -> dict[str, np.ndarray]:
        """Every stored array by its HDF5 name (optional ones only when present)."""
        out = {name: getattr(self, name) for name in _REQUIRED}
        out.update({name: getattr(self, name) for name in _OPTIONAL if getattr(self, name) is not None})
        return out

    def checksum(self) -> str:
        return content_checksum(self.arrays())

    # ------------------------------------------------------------- validation
    def validate(self, where: str = "dataset") -> None:
        """Check shapes, dtypes, episode bookkeeping and finiteness; raise OmigaInputError on the first problem."""
        T, E = self.num_transitions, self.num_episodes
        if self.obs.ndim != 3 or self.obs.shape[0] != T:
            raise OmigaInputError(where, f"'obs' has shape {list(self.obs.shape)}, expected [T={T}, N, O]")
        N, O = self.obs.shape[1], self.obs.shape[2]
        S = self.state.shape[-1] if self.state.ndim == 2 else -1
        expected = {
            "state": (T, S), "reward": (T,), "terminal": (T,), "truncated": (T,), "episode_lengths": (E,),
            "final_state": (E, S), "final_obs": (E, N, O), "obs_sizes": (N,), "action_sizes": (N,),
        }
        if self.discrete:
            expected["actions"] = (T, N)
        else:
            expected["actions"] = (T, N, self.actions.shape[-1] if self.actions.ndim == 3 else -1)
        if self.avail is not None:
            K = self.avail.shape[-1]
            expected["avail"] = (T, N, K)
            expected["final_avail"] = (E, N, K)
        elif self.final_avail is not None:
            raise OmigaInputError(where, "'final_avail' is present without 'avail'")
        for name, shape in expected.items():
            got = getattr(self, name)
            if got is None:
                raise OmigaInputError(where, f"'{name}' is missing")
            if tuple(got.shape) != shape or -1 in shape:
                raise OmigaInputError(where, f"'{name}' has shape {list(got.shape)}, expected {list(shape)}")
        if T == 0 or E == 0:
            raise OmigaInputError(where, "dataset holds no transitions")
        if int(self.episode_lengths.sum()) != T or (self.episode_lengths <= 0).any():
            raise OmigaInputError(where, f"'episode_lengths' sum to {int(self.episode_lengths.sum())} (all must be > 0), expected T={T}")
        if (self.obs_sizes > O).any() or (self.obs_sizes <= 0).any():
            raise OmigaInputError(where, f"'obs_sizes' {self.obs_sizes.tolist()} do not fit the padded observation size {O}")
        for name, array in self.arrays().items():
            if np.issubdtype(array.dtype, np.floating):
                bad = ~np.isfinite(array)
                if bad.any():
                    first = np.unravel_index(int(np.argmax(bad.reshape(-1))), array.shape)
                    raise OmigaInputError(where, f"'{name}' contains {int(bad.sum())} NaN/inf values (first at index {list(map(int, first))})")
        if self.discrete:
            if (self.actions < 0).any() or (self.actions >= self.action_sizes[None, :]).any():
                raise OmigaInputError(where, "'actions' holds discrete actions outside [0, action_sizes)")
            if self.avail is not None:
                chosen = np.take_along_axis(self.avail, self.actions[..., None].astype(np.int64), axis=-1)[..., 0]
                if not chosen.all():
                    first = np.argwhere(~chosen)[0]
                    raise OmigaInputError(where, f"'actions' picks an unavailable action {int((~chosen).sum())} times (first at index {first.tolist()})")
        ends = np.cumsum(self.episode_lengths) - 1
        inside = np.ones(T, bool)
        inside[ends] = False
        if (self.terminal[inside]).any() or (self.truncated[inside]).any():
            raise OmigaInputError(where, "'terminal'/'truncated' set in the middle of an episode")


def content_checksum(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over the arrays' names, dtypes, shapes and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}|{array.dtype.str}|{array.shape}|".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def save_dataset(dataset: MultiAgentDataset, path: str | os.PathLike) -> str:
    """Validate and write ``dataset`` to ``path`` atomically (temp file + rename). Returns the checksum."""
    path = Path(path)
    dataset.validate(str(path))
    checksum = dataset.checksum()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            for name, array in dataset.arrays().items():
                big = array.size > 4096
                f.create_dataset(name, data=array, compression="lzf" if big else None, chunks=True if big else None)
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["checksum"] = checksum
            f.attrs["metadata"] = json.dumps(dataclasses.asdict(dataset.metadata))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return checksum


def load_dataset(path: str | os.PathLike, verify: bool = True) -> MultiAgentDataset:
    """Read an omiga dataset file; raise OmigaInputError naming the file on any problem."""
    path = Path(path)
    if not path.exists():
        raise OmigaInputError(path, "no such file")
    try:
        f = h5py.File(path, "r")
    except OSError:
        raise OmigaInputError(path, "not a readable HDF5 file (corrupt or truncated)") from None
    with f:
        if "format_version" not in f.attrs:
            raise OmigaInputError(path, "not an omiga dataset (no 'format_version' attribute; use `omiga datasets import` for the paper's files)")
        version = int(f.attrs["format_version"])
        if version != FORMAT_VERSION:
            raise OmigaInputError(path, f"dataset format version {version} is not supported (expected {FORMAT_VERSION})")
        missing = [name for name in _REQUIRED if name not in f]
        if missing:
            raise OmigaInputError(path, f"missing dataset(s) {missing}")
        try:
            arrays = {name: f[name][()] for name in (*_REQUIRED, *_OPTIONAL) if name in f}
            meta = DatasetMetadata(**json.loads(f.attrs["metadata"]))
        except (OSError, KeyError, TypeError, ValueError) as error:
            raise OmigaInputError(path, f"unreadable content ({type(error).__name__}: corrupt or truncated file)") from None
        stored_checksum = str(f.attrs.get("checksum", ""))
    dataset = MultiAgentDataset(metadata=meta, **arrays)
    dataset.validate(str(path))
    if verify and dataset.checksum() != stored_checksum:
        raise OmigaInputError(path, "content checksum mismatch (file modified or corrupt)")
    return dataset


def concatenate(datasets: list[MultiAgentDataset], metadata: DatasetMetadata) -> MultiAgentDataset:
    """Join datasets episode-wise (e.g. medium + expert = medium-expert). Shapes must agree."""
    first = datasets[0]
    for other in datasets[1:]:
        if other.obs.shape[1:] != first.obs.shape[1:] or other.state.shape[1:] != first.state.shape[1:] \
                or other.actions.shape[1:] != first.actions.shape[1:]:
            raise OmigaInputError("concatenate", "datasets have different agent, observation or action shapes")
    joined = {name: np.concatenate([getattr(d, name) for d in datasets]) for name in first.arrays()
              if name not in ("obs_sizes", "action_sizes")}
    return MultiAgentDataset(obs_sizes=first.obs_sizes, action_sizes=first.action_sizes, metadata=metadata, **joined)
