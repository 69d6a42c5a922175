"""Importers of the paper's files: every transition, next row and end flag matches the paper's loaders.

Reference semantics (the paper's code):
- MuJoCo HDF5: rows with d = 1 are dropped (and the file's last row), next = row t + 1, mask = 1 - d[t + 1].
- SMAC episode files: per agent and step (g, o, a, r[0]); next = the following step, or the step itself at
  the end of the episode (whose end the paper always treats as terminal).
"""

from __future__ import annotations

import json
import os
import pickle
import sys
import zipfile
from pathlib import Path
from types import ModuleType
from typing import Any

import h5py
import numpy as np
import pytest

from helpers import LIMIT, N_ACTIONS, N_AGENTS, Exploit, make_smac_episode, train_and_evaluate, write_paper_mujoco
from omiga.data.format import MultiAgentDataset, load_dataset, save_dataset
from omiga.data.importers import import_mamujoco_hdf5, import_smac_torch, parse_paper_name
from omiga.errors import OmigaInputError


def next_rows(dataset: MultiAgentDataset) -> dict[str, np.ndarray]:
    """The next-step arrays of every transition: row t + 1 inside an episode, the episode's final_* row at its end."""
    ends = np.cumsum(dataset.episode_lengths) - 1
    out = {}
    for name in ("state", "obs", "avail"):
        array = getattr(dataset, name)
        if array is None:
            continue
        following = np.concatenate([array[1:], array[:1]])
        following[ends] = getattr(dataset, f"final_{name}")
        out[name] = following
    return out


# ------------------------------------------------------------------------------------------ MuJoCo
def paper_mujoco_loader(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The paper's ReplayBuffer.load, restated."""
    d = arrays["d"].reshape(len(arrays["d"]), 1).astype(np.float32)
    T = d.shape[0]
    rows, = np.where(np.logical_and(np.logical_not(d[:, 0]), np.arange(T) < T - 1))
    return {"rows": rows, "o": arrays["o"][rows], "s": arrays["s"][rows], "a": arrays["a"][rows],
            "r": arrays["r"][rows].reshape(-1), "mask": 1 - d[rows + 1, 0],
            "s_next": arrays["s"][rows + 1], "o_next": arrays["o"][rows + 1]}


@pytest.mark.parametrize("d_column", [True, False], ids=["d[T,1]", "d[T]"])
def test_mamujoco_import_matches_paper_loader(tmp_path: Path, d_column: bool) -> None:
    lengths = [LIMIT, 3, LIMIT, 1, 4]  # two time-limit episodes, three shorter terminal ones
    path = tmp_path / "Hopper-v2-3x1-medium.hdf5"
    arrays = write_paper_mujoco(path, lengths, open_tail=3, empty_after=1, d_column=d_column)
    dataset = import_mamujoco_hdf5(path, episode_limit=LIMIT)
    paper = paper_mujoco_loader(arrays)

    # The same transitions in the same order, with the same next rows.
    assert dataset.num_transitions == len(paper["rows"]) == sum(lengths) + 2
    np.testing.assert_array_equal(dataset.obs, paper["o"])
    np.testing.assert_array_equal(dataset.state, paper["s"][:, 0])
    np.testing.assert_array_equal(dataset.actions, paper["a"])
    np.testing.assert_array_equal(dataset.reward, paper["r"])
    following = next_rows(dataset)
    np.testing.assert_array_equal(following["obs"], paper["o_next"])
    np.testing.assert_array_equal(following["state"], paper["s_next"][:, 0])
    assert np.abs(dataset.actions).max() > 1  # actions kept unclipped

    # Episodes: the empty one is dropped, the open tail of 3 rows is a 2-transition episode.
    np.testing.assert_array_equal(dataset.episode_lengths, lengths + [2])
    # End flags: the paper's mask = 0 ends are terminal, except time-limit ends, which are truncated;
    # the open tail (mask = 1 at its last transition) is truncated too.
    ends = np.cumsum(dataset.episode_lengths) - 1
    at_limit = np.zeros(dataset.num_transitions, bool)
    at_limit[ends] = dataset.episode_lengths == LIMIT
    np.testing.assert_array_equal(dataset.terminal, (paper["mask"] == 0) & ~at_limit)
    expected_truncated = at_limit.copy()
    expected_truncated[ends[-1]] = True
    np.testing.assert_array_equal(dataset.truncated, expected_truncated)

    meta = dataset.metadata
    assert (meta.env, meta.scenario, meta.agent_conf, meta.quality, meta.obs_mode, meta.episode_limit) == \
        ("mamujoco", "Hopper", "3x1", "medium", "global", LIMIT)
    save_dataset(dataset, tmp_path / "out.h5")
    assert load_dataset(tmp_path / "out.h5").checksum() == dataset.checksum()


@pytest.mark.parametrize("name, expected", [
    ("Hopper-v2-3x1-medium", ("Hopper", "3x1", "medium")),
    ("HalfCheetah-v2-6x1-medium-replay", ("HalfCheetah", "6x1", "medium-replay")),
    ("Ant-v2-2x4-medium-expert", ("Ant", "2x4", "medium-expert")),
    ("Ant-2x4d-expert", ("Ant", "2x4d", "expert")),
    ("hopper_medium", None),
    ("Hopper-v2-medium", None),
])
def test_parse_paper_name(name: str, expected: tuple[str, str, str] | None) -> None:
    assert parse_paper_name(name) == expected


def test_mamujoco_metadata_from_arguments(tmp_path: Path) -> None:
    path = tmp_path / "data.hdf5"
    write_paper_mujoco(path, [2, LIMIT])
    with pytest.raises(OmigaInputError, match=r"cannot tell --scenario, --agent-conf, --quality from the file name"):
        import_mamujoco_hdf5(path, episode_limit=LIMIT)
    with pytest.raises(OmigaInputError, match=r"cannot tell --quality"):
        import_mamujoco_hdf5(path, scenario="Ant", agent_conf="2x4", episode_limit=LIMIT)
    dataset = import_mamujoco_hdf5(path, scenario="Ant", agent_conf="2x4", quality="expert", episode_limit=LIMIT)
    assert (dataset.metadata.scenario, dataset.metadata.quality) == ("Ant", "expert")
    named = tmp_path / "Hopper-v2-3x1-medium.hdf5"
    os.replace(path, named)
    assert import_mamujoco_hdf5(named, quality="expert", episode_limit=LIMIT).metadata.quality == "expert"


def _overwrite(path: Path, key: str, array: np.ndarray) -> None:
    with h5py.File(path, "r+") as f:
        del f[key]
        f.create_dataset(key, data=array)


@pytest.mark.parametrize("damage, message", [
    (lambda p, a: _overwrite(p, "s", a["s"] + np.arange(3, dtype=np.float32)[None, :, None]),
     "'s' differs between agents 0 and 1 at row 0"),
    (lambda p, a: _overwrite(p, "o", a["o"][:-1]), "'o' has shape"),
    (lambda p, a: _overwrite(p, "r", a["r"][:, :1].repeat(2, axis=1)), "'r' has shape"),
    (lambda p, a: _overwrite(p, "d", a["d"] * 2), "'d' holds values other than 0 and 1"),
    (lambda p, a: _overwrite(p, "a", np.where(np.arange(a["a"].size).reshape(a["a"].shape) % 7 == 3, np.nan, a["a"])),
     "'a' contains"),
])
def test_mamujoco_bad_files(tmp_path: Path, damage, message: str) -> None:
    path = tmp_path / "Hopper-v2-3x1-medium.hdf5"
    damage(path, write_paper_mujoco(path, [2, LIMIT]))
    with pytest.raises(OmigaInputError) as caught:
        import_mamujoco_hdf5(path, episode_limit=LIMIT)
    assert message in str(caught.value) and str(path) in str(caught.value)


def test_mamujoco_episode_over_the_limit(tmp_path: Path) -> None:
    path = tmp_path / "Hopper-v2-3x1-medium.hdf5"
    write_paper_mujoco(path, [2, LIMIT + 1])
    with pytest.raises(OmigaInputError, match=f"episode 1 has {LIMIT + 1} transitions, more than --episode-limit {LIMIT}"):
        import_mamujoco_hdf5(path, episode_limit=LIMIT)


# ------------------------------------------- MuJoCo files as the paper's wrapper writes them (per-agent s)
def paper_zscore(x: np.ndarray) -> np.ndarray:
    """The paper's wrapper's normalisation of one agent's vector: (x - mean(x)) / std(x), numpy's std (ddof 0)."""
    return (x - np.mean(x)) / np.std(x)


def paper_global_view(state: np.ndarray, agent: int, num_agents: int) -> np.ndarray:
    """What the paper's MaMuJoCo wrapper's get_state() / get_obs() return for one agent: zscore(state, one-hot id)."""
    agent_id = np.zeros(num_agents, np.float32)
    agent_id[agent] = 1.0
    return paper_zscore(np.concatenate([state, agent_id]))


def write_paper_wrapper_mujoco(path: Path, lengths: list[int], *, num_agents: int = 3, state_dim: int = 11,
                               act_dim: int = 1, seed: int = 0, dtype: type = np.float32) -> dict[str, np.ndarray]:
    """Record episodes as the paper's code did: every step, each agent's s and o are its global view of the
    environment observation (float64, like MuJoCo's); after each episode one d = 1 row holding the final
    observation, whether the episode ended by a terminal or by the time limit. Returns the arrays written and the
    raw states ``raw`` [T, state_dim]."""
    rng = np.random.default_rng(seed)
    done = np.concatenate([np.r_[np.zeros(length), 1.0] for length in lengths])
    T = done.size
    # Positions near 1, velocities up to ~10, as in Hopper's observation.
    raw = rng.normal(size=(T, state_dim)) * np.linspace(0.5, 10.0, state_dim) + 1.0
    views = np.stack([[paper_global_view(raw[t], i, num_agents) for i in range(num_agents)] for t in range(T)]).astype(dtype)
    arrays = {"s": views, "o": views.copy(), "a": (2.0 * rng.normal(size=(T, num_agents, act_dim))).astype(np.float32),
              "r": rng.normal(size=(T, 1)).astype(np.float32), "d": done.reshape(T, 1).astype(np.float32)}
    with h5py.File(path, "w") as f:
        for key, array in arrays.items():
            f.create_dataset(key, data=array)
    return {**arrays, "raw": raw}


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("num_agents", [2, 3, 6])
def test_mamujoco_import_reads_the_paper_wrappers_per_agent_state(tmp_path: Path, num_agents: int, dtype: type) -> None:
    """s[t, i] = zscore(concat(state, one-hot i)) differs between agents; the importer stores the raw state."""
    lengths = [LIMIT, 3, LIMIT, 2]
    path = tmp_path / f"HalfCheetah-v2-{num_agents}x1-expert.hdf5"
    arrays = write_paper_wrapper_mujoco(path, lengths, num_agents=num_agents, dtype=dtype)
    assert not np.allclose(arrays["s"][:, 0], arrays["s"][:, 1])  # the layout the importer used to refuse
    dataset = import_mamujoco_hdf5(path, episode_limit=LIMIT)
    paper = paper_mujoco_loader(arrays)

    raw = arrays["raw"]
    final_rows = np.flatnonzero(arrays["d"][:, 0])
    assert dataset.state.shape == (sum(lengths), raw.shape[1])
    scale = np.abs(raw).max()
    np.testing.assert_allclose(dataset.state, raw[paper["rows"]], rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(dataset.final_state, raw[final_rows], rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(next_rows(dataset)["state"], raw[paper["rows"] + 1], rtol=0, atol=1e-5 * scale)
    # Observations, actions, rewards and episodes as before: o kept as the paper's global view.
    np.testing.assert_array_equal(dataset.obs, paper["o"].astype(np.float32))
    np.testing.assert_array_equal(next_rows(dataset)["obs"], paper["o_next"].astype(np.float32))
    np.testing.assert_array_equal(dataset.actions, paper["a"])
    np.testing.assert_array_equal(dataset.reward, paper["r"])
    np.testing.assert_array_equal(dataset.episode_lengths, lengths)
    ends = np.cumsum(lengths) - 1
    np.testing.assert_array_equal(dataset.truncated[ends], np.array(lengths) == LIMIT)  # time-limit ends
    np.testing.assert_array_equal(dataset.terminal[ends], np.array(lengths) != LIMIT)
    assert dataset.metadata.extra["state_layout"].startswith("per agent")
    save_dataset(dataset, tmp_path / "out.h5")
    assert load_dataset(tmp_path / "out.h5").checksum() == dataset.checksum()


def test_mamujoco_both_state_layouts_give_the_same_state(tmp_path: Path) -> None:
    per_agent = tmp_path / "Hopper-v2-3x1-medium.hdf5"
    arrays = write_paper_wrapper_mujoco(per_agent, [LIMIT, 2])
    copied = tmp_path / "copied" / per_agent.name
    copied.parent.mkdir()
    with h5py.File(copied, "w") as f:
        for key in "oard":
            f.create_dataset(key, data=arrays[key])
        f.create_dataset("s", data=np.repeat(arrays["raw"][:, None], 3, axis=1).astype(np.float32))
    from_views, from_copies = import_mamujoco_hdf5(per_agent, episode_limit=LIMIT), import_mamujoco_hdf5(copied, episode_limit=LIMIT)
    np.testing.assert_allclose(from_views.state, from_copies.state, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(from_views.obs, from_copies.obs)
    assert from_copies.metadata.extra["state_layout"] == "one state copied to every agent"


@pytest.mark.parametrize("damage, message", [
    ("other-state", "'s' of agent 2 at row 7 gives another state than agent 0's (1 agent rows)"),
    ("no-id", "'s' of agent 2 at row 7 does not end in its own z-scored one-hot id (1 agent rows)"),
])
def test_mamujoco_per_agent_state_must_agree(tmp_path: Path, damage: str, message: str) -> None:
    path = tmp_path / "Hopper-v2-3x1-medium.hdf5"
    arrays = write_paper_wrapper_mujoco(path, [LIMIT, 3])
    s = arrays["s"].copy()
    if damage == "other-state":  # a well-formed global view, but of another state
        s[7, 2] = paper_global_view(arrays["raw"][7] + 0.01, 2, 3)
    else:  # agent 2's id entries reversed: it claims agent 0's id
        s[7, 2, -3:] = s[7, 2, -3:][::-1]
    _overwrite(path, "s", s)
    with pytest.raises(OmigaInputError) as caught:
        import_mamujoco_hdf5(path, episode_limit=LIMIT)
    text = str(caught.value)
    assert text.startswith(f"{path}: ") and message in text and "\n" not in text


def test_mamujoco_copied_state_must_agree_after_row_0(tmp_path: Path) -> None:
    path = tmp_path / "Hopper-v2-3x1-medium.hdf5"
    arrays = write_paper_mujoco(path, [2, LIMIT])
    s = arrays["s"].copy()
    s[4, 1] += 1
    _overwrite(path, "s", s)
    with pytest.raises(OmigaInputError, match=r"'s' differs between agents 0 and 1 at row 4 \(1 agent rows\)"):
        import_mamujoco_hdf5(path, episode_limit=LIMIT)


def test_mamujoco_single_agent_global_view_is_refused(tmp_path: Path) -> None:
    """With one agent the id entry is always 1: the z-scored vector does not fix the raw state."""
    path = tmp_path / "Hopper-v2-1x3-medium.hdf5"
    write_paper_wrapper_mujoco(path, [LIMIT, 2], num_agents=1)
    with pytest.raises(OmigaInputError, match="raw state cannot be recovered") as caught:
        import_mamujoco_hdf5(path, episode_limit=LIMIT)
    assert str(caught.value).startswith(f"{path}: ") and "\n" not in str(caught.value)
    # A one-agent file holding the raw state (not z-scored) imports as before.
    raw = tmp_path / "Hopper-v2-1x3-expert.hdf5"
    arrays = write_paper_mujoco(raw, [LIMIT, 2], num_agents=1)
    np.testing.assert_array_equal(import_mamujoco_hdf5(raw, episode_limit=LIMIT).final_state[-1], arrays["s"][-1, 0])


@pytest.mark.parametrize("layout", ["copied", "per-agent"])
@pytest.mark.parametrize("chunk_rows", [1, 2, 5, 13])
def test_mamujoco_chunked_import_equals_reading_whole(tmp_path: Path, layout: str, chunk_rows: int) -> None:
    path = tmp_path / "Hopper-v2-3x1-medium.hdf5"
    if layout == "copied":
        write_paper_mujoco(path, [LIMIT, 3, LIMIT, 1, 4], open_tail=3, empty_after=1)
    else:
        write_paper_wrapper_mujoco(path, [LIMIT, 3, LIMIT, 1, 4])
    whole = import_mamujoco_hdf5(path, episode_limit=LIMIT, chunk_rows=10 ** 6)
    chunked = import_mamujoco_hdf5(path, episode_limit=LIMIT, chunk_rows=chunk_rows)
    assert chunked.checksum() == whole.checksum() and chunked.metadata == whole.metadata


def test_mamujoco_chunked_errors_name_the_whole_files_index(tmp_path: Path) -> None:
    path = tmp_path / "Hopper-v2-3x1-medium.hdf5"
    arrays = write_paper_mujoco(path, [LIMIT, 3, LIMIT])
    o = arrays["o"].copy()
    o[9, 2, 1] = np.nan
    o[15, 0, 0] = np.inf
    _overwrite(path, "o", o)
    with pytest.raises(OmigaInputError, match=r"'o' contains 2 NaN/inf values \(first at index \[9, 2, 1\]\)"):
        import_mamujoco_hdf5(path, episode_limit=LIMIT, chunk_rows=4)


def test_the_readmes_import_flow_trains_and_evaluates_in_real_mamujoco(tmp_path: Path, run_cli) -> None:
    """README: `omiga datasets import` a paper file, `omiga train` it with evaluation, `omiga eval` the run. The
    paper's files give every agent the full observation: the run evaluates in the 3-agent Hopper 3x1, whose agents
    each see the whole state, through the same global view the file stores."""
    source = tmp_path / "Hopper-v2-3x1-medium.hdf5"
    # Hopper 3x1's sizes (state 11, 3 agents with one actuator each); a 1000-step episode is 1001 rows
    arrays = write_paper_wrapper_mujoco(source, [1000, 40, 30])
    assert arrays["d"].shape[0] == 1001 + 41 + 31
    imported = tmp_path / "hopper-medium.h5"
    code, out, err = run_cli("datasets", "import", "--format", "mamujoco-hdf5", source, imported)
    assert code == 0, err
    assert "1,070 transitions in 3 episodes (2 terminal; 1 at the 1000-step time limit, imported as truncated" in out
    dataset = load_dataset(imported)
    np.testing.assert_array_equal(dataset.episode_lengths, [1000, 40, 30])
    np.testing.assert_array_equal(dataset.truncated[np.cumsum(dataset.episode_lengths) - 1], [True, False, False])

    results, evaluated = train_and_evaluate(run_cli, imported, tmp_path / "run")
    assert results["run"]["learner_spec"]["num_agents"] == 3 and results["run"]["learner_spec"]["obs_dim"] == 14
    assert evaluated["step"] == 200 and len(evaluated["return_mean"]) == 1


# -------------------------------------------------------------------------------------------- SMAC
def paper_smac_loader(episodes: list[list[list[list[Any]]]]) -> dict[str, np.ndarray]:
    """The paper's load_data, restated per transition (agents stacked on axis 1)."""
    g, o, a, r, g_next, o_next, ava_next = ([] for _ in range(7))
    for episode in episodes:
        for i in range(len(episode[0])):
            nxt = min(i + 1, len(episode[0]) - 1)
            g.append(np.concatenate([np.asarray(traj[i][0]) for traj in episode]))
            o.append([traj[i][1] for traj in episode])
            a.append([int(np.asarray(traj[i][2]).reshape(-1)[0]) for traj in episode])
            r.append(episode[0][i][3][0])
            g_next.append(np.concatenate([np.asarray(traj[nxt][0]) for traj in episode]))
            o_next.append([traj[nxt][1] for traj in episode])
            ava_next.append([traj[nxt][5] for traj in episode])
    return {key: np.asarray(value) for key, value in
            dict(g=g, o=o, a=a, r=r, g_next=g_next, o_next=o_next, ava_next=ava_next).items()}


@pytest.fixture
def smac_dir(tmp_path: Path, torch: ModuleType) -> tuple[Path, list[list[list[list[Any]]]]]:
    """A directory of episode files; returns it and the usable episodes in the importer's (sorted) order."""
    rng = np.random.default_rng(7)
    folder = tmp_path / "5m_vs_6m" / "good"
    folder.mkdir(parents=True)
    last = make_smac_episode(rng, 4, done_last=False)
    pair = [make_smac_episode(rng, 5), make_smac_episode(rng, LIMIT)]
    torch.save(last, folder / "ep_10.pt")  # written first, read last
    torch.save(make_smac_episode(rng, 3, ragged=True), folder / "ep_05.pt")  # skipped, as the paper does
    torch.save(pair, folder / "ep_02.pt")  # a file holding a list of episodes
    return folder, [*pair, last]


def test_smac_import_matches_paper_loader(smac_dir: tuple[Path, list]) -> None:
    folder, episodes = smac_dir
    dataset = import_smac_torch(folder, scenario="5m_vs_6m", quality="good")
    paper = paper_smac_loader(episodes)
    np.testing.assert_array_equal(dataset.episode_lengths, [5, LIMIT, 4])
    np.testing.assert_array_equal(dataset.state, paper["g"])
    np.testing.assert_array_equal(dataset.obs, paper["o"])
    np.testing.assert_array_equal(dataset.actions, paper["a"])
    np.testing.assert_array_equal(dataset.reward, paper["r"])
    following = next_rows(dataset)
    np.testing.assert_array_equal(following["state"], paper["g_next"])
    np.testing.assert_array_equal(following["obs"], paper["o_next"])
    np.testing.assert_array_equal(following["avail"], paper["ava_next"].astype(bool))
    avail = np.asarray([[traj[i][5] for traj in ep] for ep in episodes for i in range(len(ep[0]))], bool)
    np.testing.assert_array_equal(dataset.avail, avail)
    assert dataset.actions.dtype == np.int32 and dataset.discrete
    # Ends: terminal where the last step's done flags are set; the third episode stopped without them.
    ends = np.cumsum(dataset.episode_lengths) - 1
    np.testing.assert_array_equal(dataset.terminal[ends], [True, True, False])
    np.testing.assert_array_equal(dataset.truncated[ends], [False, False, True])
    assert dataset.terminal.sum() + dataset.truncated.sum() == 3
    meta = dataset.metadata
    assert (meta.env, meta.scenario, meta.quality, meta.extra["skipped_episodes"]) == ("smac", "5m_vs_6m", "good", 1)
    np.testing.assert_array_equal(dataset.action_sizes, [N_ACTIONS] * N_AGENTS)


def test_smac_episode_limit_and_max_episodes(smac_dir: tuple[Path, list]) -> None:
    folder, _ = smac_dir
    dataset = import_smac_torch(folder, scenario="5m_vs_6m", episode_limit=LIMIT)
    np.testing.assert_array_equal(dataset.truncated[np.cumsum(dataset.episode_lengths) - 1], [False, True, True])
    assert dataset.metadata.episode_limit == LIMIT
    first_two = import_smac_torch(folder, scenario="5m_vs_6m", max_episodes=2)
    np.testing.assert_array_equal(first_two.episode_lengths, [5, LIMIT])
    single = import_smac_torch(folder / "ep_10.pt", scenario="5m_vs_6m")
    assert single.num_episodes == 1 and single.metadata.episode_limit == 4


def test_smac_reads_files_written_under_numpy_1(tmp_path: Path, torch: ModuleType) -> None:
    """numpy 1.x pickles name numpy.core.multiarray; rewrite a file that way and import it."""
    source = tmp_path / "new.pt"
    torch.save(make_smac_episode(np.random.default_rng(0), 3), source)
    with zipfile.ZipFile(source) as archive:
        entries = {info.filename: archive.read(info) for info in archive.infolist()}
    pickled = next(name for name in entries if name.endswith("data.pkl"))
    assert b"numpy._core.multiarray" in entries[pickled]
    entries[pickled] = entries[pickled].replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    old = tmp_path / "old.pt"
    with zipfile.ZipFile(old, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)
    np.testing.assert_array_equal(import_smac_torch(old, scenario="3m").obs, import_smac_torch(source, scenario="3m").obs)


@pytest.mark.parametrize("writer", ["torch.save", "pickle.dump"])
def test_smac_refuses_malicious_pickles_without_side_effects(tmp_path: Path, writer: str, torch: ModuleType) -> None:
    target = tmp_path / "pwned"
    path = tmp_path / "episode.pt"
    payload = [[[np.zeros(2), np.zeros(2), [0], [0.0], True, Exploit(target)]]]
    if writer == "torch.save":
        torch.save(payload, path)
    else:
        with open(path, "wb") as f:
            pickle.dump(payload, f)
    with pytest.raises(OmigaInputError, match="refuses to unpickle arbitrary objects") as caught:
        import_smac_torch(path, scenario="3m")
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)
    assert not target.exists()


def test_smac_bad_inputs(tmp_path: Path, torch: ModuleType) -> None:
    good = tmp_path / "good.pt"
    torch.save(make_smac_episode(np.random.default_rng(1), 3), good)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(OmigaInputError, match="not a readable torch file"):
        import_smac_torch(cut, scenario="3m")
    odd = tmp_path / "odd.pt"
    torch.save({"not": "episodes"}, odd)
    with pytest.raises(OmigaInputError, match="not the SMAC episode layout"):
        import_smac_torch(odd, scenario="3m")
    with pytest.raises(OmigaInputError, match="no such file or directory"):
        import_smac_torch(tmp_path / "missing", scenario="3m")
    with pytest.raises(OmigaInputError, match="--scenario: the SMAC map name is required"):
        import_smac_torch(good, scenario="")


def test_smac_without_torch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    episode = tmp_path / "0.pt"
    episode.write_bytes(b"PK")
    monkeypatch.setitem(sys.modules, "torch", None)  # as if PyTorch were not installed
    with pytest.raises(OmigaInputError, match=r"0.pt: reading SMAC torch files needs PyTorch: pip install 'omiga\[torch\]'"):
        import_smac_torch(episode, scenario="3m")


def test_imported_smac_episodes_train_through_the_same_path(smac_dir: tuple[Path, list], tmp_path: Path, run_cli) -> None:
    """The paper's SMAC files feed `omiga train` like any dataset; evaluating needs the real game, and
    without it the run stops with one line before anything is written."""
    folder, _ = smac_dir
    out_file = tmp_path / "smac.h5"
    code, _, err = run_cli("datasets", "import", "--format", "smac-torch", folder, out_file, "--scenario", "5m_vs_6m",
                           "--quality", "good")
    assert code == 0, err
    code, out, err = run_cli("train", "--dataset", out_file, "--steps", "20", "--log-every", "10", "--no-eval",
                             "--out", tmp_path / "run", "--no-progress", "--no-tensorboard")
    assert code == 0, err
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    assert results["step"] == 20 and results["run"]["train"]["obs_mode"] == "local"
    code, out, err = run_cli("train", "--dataset", out_file, "--steps", "20", "--out", tmp_path / "run2", "--no-progress")
    assert code == 2 and err.count("\n") == 1 and "StarCraft II" in err
    assert not (tmp_path / "run2").exists()
