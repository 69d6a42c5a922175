"""og-marl's flashbax Vaults (``omiga datasets import --format og-marl-vault``, :mod:`omiga.data.og_marl`).

Every vault here is written with flashbax as og-marl's recorders write theirs: a trajectory buffer with one stream
(``fbx.make_trajectory_buffer(add_batch_size=1, ...)``) whose state goes to
``Vault(vault_name="<scenario>.vlt", rel_dir=<base>/<source>/<env>, vault_uid=<uid>)``, with og-marl's keys,
per-row shapes and dtypes: observations [N, O] f32 (zero-padded), actions [N, A] f32 or [N] i32, rewards [N],
terminals and truncations [N] (float32 in SMAC's vaults, bool from gymnasium-robotics), infos.state [S] f32 and,
for SMAC, infos.legals [N, K] f32. Row t holds o_t, a_t, r_t and step t's end flags.
"""

from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from helpers import train_and_evaluate
from omiga.data.format import load_dataset
from omiga.data.importers import import_mamujoco_hdf5
from omiga.data.og_marl import TASKS, import_og_marl_vault
from omiga.errors import OmigaInputError
from test_cli_datasets import assert_one_line_error
from test_importers import write_paper_wrapper_mujoco

fbx = pytest.importorskip("flashbax")

HOPPER_OBS = (8, 9, 8)  # gymnasium-robotics' Hopper 3x1 local views (agent_obsk 1); state 11, one actuator each


def write_vault(base: Path, key: str, uid: str, rows: dict[str, Any]) -> Path:
    """Write ``rows`` (og-marl's keys, each [T, ...]; ``infos`` a dict) into ``base/<source>/<env>/<scenario>.vlt/uid``
    with flashbax, as og-marl's FlashbaxReplayBuffer does; returns the ``.vlt`` folder."""
    import jax

    from flashbax.vault import Vault

    source, env, scenario = key.split("/")
    T = len(rows["rewards"])
    buffer = fbx.make_trajectory_buffer(add_batch_size=1, sample_batch_size=1, sample_sequence_length=1, period=1,
                                        min_length_time_axis=1, max_length_time_axis=T + 1)
    state = buffer.init(jax.tree.map(lambda x: x[0], rows))
    state = buffer.add(state, jax.tree.map(lambda x: x[None], rows))
    Vault(vault_name=f"{scenario}.vlt", experience_structure=state.experience, rel_dir=str(base / source / env),
          vault_uid=uid).write(state)
    return base / source / env / f"{scenario}.vlt"


def flags(lengths: list[int], ends: list[str], num_agents: int, dtype: type) -> tuple[np.ndarray, np.ndarray]:
    """Per-agent terminals and truncations [T, N] of episodes of ``lengths`` ending ``terminal``, ``truncated``,
    ``both`` (gymnasium: terminated at the time limit) or ``cut`` (no flag: the data stop)."""
    terminals, truncations = [], []
    for length, end in zip(lengths, ends):
        term, trunc = np.zeros(length, bool), np.zeros(length, bool)
        term[-1], trunc[-1] = end in ("terminal", "both"), end in ("truncated", "both")
        terminals.append(term)
        truncations.append(trunc)
    return tuple(np.repeat(np.concatenate(f)[:, None], num_agents, axis=1).astype(dtype)
                 for f in (terminals, truncations))


def hopper_rows(lengths: list[int], ends: list[str], seed: int = 0, width: int = 9) -> dict[str, Any]:
    """og_marl/gymnasium_mamujoco/3hopper rows: local views padded to the widest (9), actions of 1 actuator as the
    policy gave them (sometimes outside [-1, 1]), bool end flags."""
    rng = np.random.default_rng(seed)
    T = sum(lengths)
    obs = rng.normal(size=(T, 3, width)).astype(np.float32)
    for agent, size in enumerate(HOPPER_OBS):
        obs[:, agent, size:] = 0.0
    reward = rng.normal(size=T).astype(np.float32)
    terminals, truncations = flags(lengths, ends, 3, bool)
    return {"observations": obs, "actions": rng.uniform(-1.2, 1.2, size=(T, 3, 1)).astype(np.float32),
            "rewards": np.repeat(reward[:, None], 3, axis=1), "terminals": terminals, "truncations": truncations,
            "infos": {"state": rng.normal(size=(T, 11)).astype(np.float32)}}


def smac_rows(lengths: list[int], ends: list[str], *, agents: int, obs: int, state: int, actions: int,
              seed: int = 0) -> dict[str, Any]:
    """SMAC rows as og-marl's SMACv1 wrapper records them: int32 actions, each legal under the row's float32 legals,
    float32 end flags (SMAC ends the episode at the time limit with a terminal)."""
    rng = np.random.default_rng(seed)
    T = sum(lengths)
    legals = (rng.random((T, agents, actions)) < 0.5).astype(np.float32)
    chosen = rng.integers(actions, size=(T, agents))
    np.put_along_axis(legals, chosen[..., None], 1.0, axis=-1)
    reward = rng.random(T).astype(np.float32)
    terminals, truncations = flags(lengths, ends, agents, np.float32)
    return {"observations": rng.normal(size=(T, agents, obs)).astype(np.float32), "actions": chosen.astype(np.int32),
            "rewards": np.repeat(reward[:, None], agents, axis=1), "terminals": terminals, "truncations": truncations,
            "infos": {"state": rng.normal(size=(T, state)).astype(np.float32), "legals": legals}}


def omiga_rows(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """OMIGA's HDF5 rows (``s, o, a, r, d``, a closing d = 1 row after each episode) as og-marl converted them to a
    vault: one row per file row, d as every agent's terminal, r copied to every agent, agent 0's s as the state."""
    T, N = arrays["o"].shape[:2]
    done = np.repeat(arrays["d"].reshape(T, 1), N, axis=1).astype(np.float32)
    return {"observations": arrays["o"].astype(np.float32), "actions": arrays["a"],
            "rewards": np.repeat(arrays["r"].reshape(T, 1), N, axis=1), "terminals": done,
            "truncations": np.zeros_like(done), "infos": {"state": arrays["s"][:, 0].astype(np.float32)}}


def hopper_sizes(scenario: str, agent_conf: str, agent_obsk: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    assert (scenario, agent_conf, agent_obsk) == ("Hopper", "3x1", 1)
    return HOPPER_OBS, (1, 1, 1)


# ------------------------------------------------------------------------------------------- MaMuJoCo
def test_gymnasium_vault_rows_become_transitions(tmp_path: Path) -> None:
    lengths, ends = [6, 3, 6, 4], ["truncated", "terminal", "both", "cut"]
    rows = hopper_rows(lengths, ends)
    vault = write_vault(tmp_path / "vaults", "og_marl/gymnasium_mamujoco/3hopper", "Replay", rows)
    dataset = import_og_marl_vault(vault, episode_limit=6, env_sizes=hopper_sizes)

    last = np.cumsum(lengths) - 1
    np.testing.assert_array_equal(dataset.episode_lengths, lengths)
    np.testing.assert_array_equal(dataset.obs, rows["observations"])
    np.testing.assert_array_equal(dataset.state, rows["infos"]["state"])
    np.testing.assert_array_equal(dataset.actions, rows["actions"])
    np.testing.assert_array_equal(dataset.reward, rows["rewards"][:, 0])
    # no observation after an episode's last step is stored: its final rows repeat the last one
    np.testing.assert_array_equal(dataset.final_obs, rows["observations"][last])
    np.testing.assert_array_equal(dataset.final_state, rows["infos"]["state"][last])
    # truncation flag: time limit; terminal flag with or without truncation: terminal; no flag at the end: cut off
    np.testing.assert_array_equal(dataset.terminal[last], [False, True, True, False])
    np.testing.assert_array_equal(dataset.truncated[last], [True, False, False, True])
    assert dataset.metadata.extra["episode_ends"] == {"terminal": 2, "time_limit": 1, "cut_off": 1}
    np.testing.assert_array_equal(dataset.obs_sizes, HOPPER_OBS)
    np.testing.assert_array_equal(dataset.action_sizes, [1, 1, 1])
    meta = dataset.metadata
    assert (meta.env, meta.scenario, meta.agent_conf, meta.obs_mode, meta.agent_obsk, meta.quality, meta.episode_limit) \
        == ("mamujoco", "Hopper", "3x1", "local", 1, "replay", 6)
    og_marl = meta.extra["og_marl"]
    assert og_marl["vault"] == "og_marl/gymnasium_mamujoco/3hopper" and og_marl["evaluates"]
    assert og_marl["actions_outside_unit_box"] == int((np.abs(rows["actions"]) > 1).sum()) > 0


def test_omiga_copies_import_as_the_papers_own_files(tmp_path: Path) -> None:
    """og-marl's copy of an OMIGA dataset holds the paper file's rows: it imports to exactly what the paper's file
    imports to (closing rows dropped as transitions, raw state recovered from the global views)."""
    paper = tmp_path / "Hopper-v2-3x1-medium.hdf5"
    arrays = write_paper_wrapper_mujoco(paper, [6, 3, 6, 2])
    vault = write_vault(tmp_path / "vaults", "omiga/mamujoco/3hopper", "Medium", omiga_rows(arrays))
    from_vault = import_og_marl_vault(vault, episode_limit=6)
    from_paper = import_mamujoco_hdf5(paper, episode_limit=6)
    for name, array in from_paper.arrays().items():
        np.testing.assert_array_equal(getattr(from_vault, name), array, err_msg=name)
    meta = from_vault.metadata
    assert (meta.env, meta.scenario, meta.agent_conf, meta.obs_mode, meta.agent_obsk, meta.quality) \
        == ("mamujoco", "Hopper", "3x1", "global", None, "medium")
    assert meta.extra["episode_ends"] == from_paper.metadata.extra["episode_ends"] == \
        {"terminal": 2, "time_limit": 2, "cut_off": 0}
    transitions = arrays["d"][:, 0] == 0
    assert meta.extra["og_marl"]["actions_outside_unit_box"] == int((np.abs(arrays["a"][transitions]) > 1).sum())
    assert any("MuJoCo 2.0" in note for note in meta.extra["og_marl"]["notes"])


def test_reading_in_chunks_equals_reading_whole(tmp_path: Path, monkeypatch) -> None:
    """Vaults are read a few percent at a time (flashbax reads by percentiles), and their global views decoded a
    few rows at a time: the smallest chunks (1%, many of them empty here) give the same dataset."""
    from omiga.data import og_marl

    arrays = write_paper_wrapper_mujoco(tmp_path / "paper.hdf5", [6, 3, 6, 2])
    vault = write_vault(tmp_path / "vaults", "omiga/mamujoco/3hopper", "Medium", omiga_rows(arrays))
    whole = import_og_marl_vault(vault, episode_limit=6)
    monkeypatch.setattr(og_marl, "CHUNK_BYTES", 1)
    chunked = import_og_marl_vault(vault, episode_limit=6)
    assert chunked.checksum() == whole.checksum() and chunked.metadata == whole.metadata


@pytest.mark.parametrize("agent, entry, message", [(1, 13, "does not end in its own z-scored one-hot id"),
                                                   (2, 3, "gives another state than agent 0's")])
def test_omiga_copies_must_hold_global_views(tmp_path: Path, agent: int, entry: int, message: str) -> None:
    rows = omiga_rows(write_paper_wrapper_mujoco(tmp_path / "paper.hdf5", [6, 3]))
    rows["observations"][4, agent, entry] += 0.5  # entries 11-13 are the id, the state's 11 come first
    vault = write_vault(tmp_path / "vaults", "omiga/mamujoco/3hopper", "Medium", rows)
    with pytest.raises(OmigaInputError, match=f"'observations' of agent {agent} at row 4 {message}"):
        import_og_marl_vault(vault, episode_limit=6)


# ----------------------------------------------------------------------------------------------- SMAC
@pytest.mark.parametrize("key, limit, sizes", [("og_marl/smac_v1/3m", 60, (3, 30, 48, 9)),
                                               ("omiga/smac_v1/5m_vs_6m", 70, (5, 124, 780, 12))])
def test_smac_vaults_keep_legal_actions_and_state(tmp_path: Path, key: str, limit: int, sizes: tuple) -> None:
    agents, obs, state, actions = sizes
    lengths, ends = [limit, 7, 3], ["terminal", "terminal", "cut"]
    rows = smac_rows(lengths, ends, agents=agents, obs=obs, state=state, actions=actions)
    vault = write_vault(tmp_path / "vaults", key, "Good", rows)
    dataset = import_og_marl_vault(vault / "Good")

    last = np.cumsum(lengths) - 1
    np.testing.assert_array_equal(dataset.actions, rows["actions"])
    assert dataset.actions.dtype == np.int32 and dataset.discrete
    np.testing.assert_array_equal(dataset.avail, rows["infos"]["legals"] == 1)
    np.testing.assert_array_equal(dataset.final_avail, rows["infos"]["legals"][last] == 1)
    np.testing.assert_array_equal(dataset.state, rows["infos"]["state"])
    np.testing.assert_array_equal(dataset.action_sizes, [actions] * agents)
    # SMAC flags its time-limit end terminal: an episode of exactly the map's limit ended there
    np.testing.assert_array_equal(dataset.truncated[last], [True, False, True])
    assert dataset.metadata.extra["episode_ends"] == {"terminal": 1, "time_limit": 1, "cut_off": 1}
    assert dataset.metadata.extra["og_marl"]["time_limit_ends_flagged_terminal"] == 1
    meta = dataset.metadata
    assert (meta.env, meta.scenario, meta.obs_mode, meta.episode_limit, meta.quality) == \
        ("smac", key.rsplit("/", 1)[1], "local", limit, "good")
    assert meta.extra["og_marl"]["evaluates"] == key.startswith("og_marl/")

    first_two = import_og_marl_vault(vault, max_episodes=2)
    np.testing.assert_array_equal(first_two.episode_lengths, lengths[:2])
    np.testing.assert_array_equal(first_two.avail, dataset.avail[:sum(lengths[:2])])


# ------------------------------------------------------------------------------ the command line flow
def _gymnasium_hopper(base: Path) -> tuple[Path, str, str]:
    write_vault(base, "og_marl/gymnasium_mamujoco/3hopper", "Replay",
                hopper_rows([1000, 40, 30], ["truncated", "terminal", "terminal"]))
    return (base / "og_marl" / "gymnasium_mamujoco" / "3hopper.vlt",
            "1,070 transitions in 3 episodes (2 terminal; 1 at the 1000-step time limit, imported as truncated "
            "(0 of them flagged terminal in the vault))", "action entries lie outside [-1, 1]")


def _omiga_hopper(base: Path) -> tuple[Path, str, str]:
    arrays = write_paper_wrapper_mujoco(base.parent / "rows.hdf5", [1000, 40, 30])
    write_vault(base, "omiga/mamujoco/3hopper", "Medium", omiga_rows(arrays))
    return (base / "omiga" / "mamujoco" / "3hopper.vlt" / "Medium",
            "1,070 transitions in 3 episodes (2 terminal; 1 at the 1000-step time limit, imported as truncated "
            "(1 of them flagged terminal in the vault))", "MuJoCo 2.0")


@pytest.mark.parametrize("make", [_gymnasium_hopper, _omiga_hopper], ids=["gymnasium_mamujoco", "omiga-copy"])
def test_imported_vaults_train_and_evaluate_in_real_mamujoco(tmp_path: Path, run_cli, make) -> None:
    """`omiga datasets import --format og-marl-vault`, then `omiga train` with evaluation in the 3-agent Hopper 3x1
    (the local view checked against the adapter's own sizes; OMIGA's global view), then `omiga eval` the run."""
    source, summary, note = make(tmp_path / "vaults")
    imported = tmp_path / "hopper.h5"
    code, out, err = run_cli("datasets", "import", "--format", "og-marl-vault", source, imported)
    assert code == 0, err
    assert summary in out and note in out, out
    dataset = load_dataset(imported)
    np.testing.assert_array_equal(dataset.episode_lengths, [1000, 40, 30])

    results, _ = train_and_evaluate(run_cli, imported, tmp_path / "run")
    assert results["run"]["learner_spec"]["num_agents"] == 3


# --------------------------------------------------------------------------------------- bad vaults
def test_bad_vaults_one_line_exit_2(run_cli, tmp_path: Path) -> None:
    out_path = tmp_path / "out.h5"
    base = tmp_path / "vaults"

    def refused(source: Path, *extra: str, names: str | Path | None = None) -> str:
        result = run_cli("datasets", "import", "--format", "og-marl-vault", source, out_path, *extra)
        return assert_one_line_error(*result, source if names is None else names)

    good = hopper_rows([6, 3], ["truncated", "terminal"])
    key = "og_marl/gymnasium_mamujoco/3hopper"
    assert "no such file or directory" in refused(base / "og_marl" / "nothing.vlt")
    (tmp_path / "a-file").write_text("")
    assert "is a file" in refused(tmp_path / "a-file")
    vault = write_vault(base, key, "Replay", good)
    assert "is not an og-marl vault" in refused(vault.parent)
    write_vault(base, key, "Poor", good)
    assert "holds 2 datasets (Poor, Replay); pick one" in refused(vault, names="--quality")
    assert "has no dataset 'Good' (it holds: Poor, Replay)" in refused(vault, "--quality", "Good", names="--quality")
    assert "is only supported with --format mamujoco-hdf5" in refused(vault / "Poor", "--agent-conf", "3x1",
                                                                        names="--agent-conf")
    # the observations' width and zero padding are checked against gymnasium-robotics' own Hopper 3x1
    wide = write_vault(base / "wide", key, "Replay", hopper_rows([6, 3], ["truncated", "terminal"], width=10))
    assert "observation sizes [8, 9, 8]" in refused(wide / "Replay")
    padded = hopper_rows([6, 3], ["truncated", "terminal"])
    padded["observations"][2, 0, 8] = 1.0
    padded_vault = write_vault(base / "padded", key, "Replay", padded)
    assert "'observations' of agent 0 are nonzero past its 8 entries" in refused(padded_vault)
    assert "more than the 4-step time limit" in refused(vault / "Poor", "--episode-limit", "4")

    # partial vaults: an unzip that stopped before a dataset's metadata, or before its data files
    partial = write_vault(base / "partial", key, "Replay", good) / "Replay"
    shutil.rmtree(partial / "d")
    assert "flashbax cannot open it" in refused(partial)
    (partial / "metadata.json").unlink()
    assert "has no metadata.json (it holds: manifest.ocdbt)" in refused(partial)
    empty = base / "empty" / "og_marl" / "gymnasium_mamujoco" / "3hopper.vlt"
    empty.mkdir(parents=True)
    assert "holds no dataset folders" in refused(empty)

    # layouts that are not og-marl's
    no_truncations = {name: value for name, value in good.items() if name != "truncations"}
    assert "missing key(s) ['truncations']" in refused(write_vault(base / "keys", key, "Replay", no_truncations))
    other_agents = {**good, "rewards": np.zeros((9, 4), np.float32)}
    assert "'rewards' has per-row shape [4], expected [N] with N = 3 agents" in refused(
        write_vault(base / "agents", key, "Replay", other_agents))
    split = hopper_rows([6, 3], ["truncated", "terminal"])
    split["terminals"][8, 2] = False
    assert "'terminals' differ between agents at row 8" in refused(write_vault(base / "split", key, "Replay", split))

    # scenarios without a mapping onto omiga's environments, or that the folders do not name
    smac_v2 = write_vault(base, "og_marl/smac_v2/terran_5_vs_5", "Replay",
                          smac_rows([4], ["terminal"], agents=5, obs=8, state=6, actions=4))
    assert "og-marl dataset 'og_marl/smac_v2/terran_5_vs_5' has no mapping" in refused(smac_v2)
    loose = tmp_path / "loose"
    shutil.copytree(vault, loose / "2halfcheetah.vlt")
    assert "pass --scenario SOURCE/ENV/SCENARIO" in refused(loose / "2halfcheetah.vlt" / "Replay",
                                                            names=loose / "2halfcheetah.vlt")
    assert "unknown og-marl dataset 'og_marl/mamujoco/9cheetah'" in refused(
        vault / "Replay", "--scenario", "og_marl/mamujoco/9cheetah", names="--scenario")
    assert not out_path.exists()


def test_a_loose_vault_imports_with_its_scenario_named(tmp_path: Path) -> None:
    """A vault unzipped outside og-marl's <source>/<env>/ folders imports when its name is one source's only, or with
    --scenario."""
    rows = hopper_rows([6, 3], ["truncated", "terminal"])
    vault = write_vault(tmp_path / "a" / "b", "x/y/3hopper", "Replay", rows)
    with pytest.raises(OmigaInputError, match="is in several sources"):
        import_og_marl_vault(vault, scenario="3hopper", env_sizes=hopper_sizes)
    dataset = import_og_marl_vault(vault, scenario="og_marl/gymnasium_mamujoco/3hopper", env_sizes=hopper_sizes,
                                   episode_limit=6)
    assert dataset.metadata.extra["og_marl"]["vault"] == "og_marl/gymnasium_mamujoco/3hopper"
    corridor = write_vault(tmp_path / "c" / "d", "x/y/corridor", "Poor",
                           smac_rows([5], ["terminal"], agents=6, obs=10, state=12, actions=7))
    assert import_og_marl_vault(corridor).metadata.extra["og_marl"]["vault"] == "omiga/smac_v1/corridor"


def test_a_vault_over_the_memory_limit_is_refused_before_reading(tmp_path: Path, monkeypatch) -> None:
    vault = write_vault(tmp_path / "vaults", "og_marl/gymnasium_mamujoco/3hopper", "Replay",
                        hopper_rows([6, 3], ["truncated", "terminal"]))
    monkeypatch.setenv("OMIGA_MEMORY_LIMIT", "1000")
    with pytest.raises(OmigaInputError, match=r"'observations' \[9, 3, 9\] float32.*importing it needs about .*more "
                                              "than the 1000 B that OMIGA_MEMORY_LIMIT allows"):
        import_og_marl_vault(vault, env_sizes=hopper_sizes)


def test_without_flashbax_the_import_says_what_to_install(tmp_path: Path, monkeypatch) -> None:
    vault = write_vault(tmp_path / "vaults", "og_marl/gymnasium_mamujoco/3hopper", "Replay",
                        hopper_rows([6, 3], ["truncated", "terminal"]))
    monkeypatch.setitem(sys.modules, "flashbax.vault", None)
    with pytest.raises(OmigaInputError, match=r"needs flashbax: pip install 'omiga\[og-marl\]'"):
        import_og_marl_vault(vault, env_sizes=hopper_sizes)


def test_every_mapped_mamujoco_task_builds_in_gymnasium_robotics() -> None:
    """Each og-marl MaMuJoCo scenario maps onto an agent_conf that gymnasium-robotics builds (Walker2d 2x3 and Ant 4x2
    among them); with og-marl's agent count and, for its local views, one actuator partition per agent."""
    from omiga.envs.mamujoco import mamujoco_spec

    for task in TASKS.values():
        if task.env == "mamujoco":
            spec = mamujoco_spec(task.scenario, task.agent_conf, 1 if task.local_view else None)
            assert spec.num_agents == int(task.agent_conf.split("x")[0]), task.key


def test_the_datasets_page_maps_every_supported_vault() -> None:
    """docs/datasets/og-marl.md's mapping table names every og-marl dataset the importer maps, and no other."""
    page = (Path(__file__).resolve().parents[1] / "docs" / "datasets" / "og-marl.md").read_text()
    table = page.split("## Mapping onto omiga's tasks", 1)[1].split("\n\n", 2)[1]
    named = set(re.findall(r"`([a-z_]+/[0-9a-z_]+/[0-9a-z_]+)`", table))
    assert named == set(TASKS)
