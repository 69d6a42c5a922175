"""The behaviour policies' noise-free returns (``behaviour_policies``, issue 55 item 1): the registry field and its
validation, scripts/behaviour/policy_returns.py (real noise-free rollouts, resumable, each policy once), the cards
and ``omiga datasets list`` / ``info``."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import load_script, registry_load_error

from omiga.datasets import cards
from omiga.datasets import registry as reg
from omiga.errors import OmigaInputError

REPO = Path(__file__).resolve().parents[1]
REGISTRY = reg.load_registry()
NAMES = sorted(REGISTRY["datasets"])
SCRIPT = load_script(REPO / "scripts" / "behaviour" / "policy_returns.py", "policy_returns")


def item(policy: str = "hopper-3x1/medium.policy.msgpack", mean: float = 700.0, **more: Any) -> dict[str, Any]:
    return {"policy": policy, "episodes": 32, "seed": 0, "mean": mean, "std": 5.0, **more}


# ------------------------------------------------------------------------------------------ the registry field
@pytest.mark.parametrize("name", NAMES)
def test_every_entry_has_the_noise_free_return_of_each_of_its_behaviour_policies(name: str) -> None:
    entry = REGISTRY["datasets"][name]
    assert reg.BEHAVIOUR_POLICIES in entry, f"{name}: run scripts/behaviour/policy_returns.py {name}"
    items = entry[reg.BEHAVIOUR_POLICIES]
    assert [i["policy"] for i in items] == reg.recipe_policy_files(name), f"{name}: stale, rerun with --force"
    assert reg.behaviour_policies_problem(items) is None
    assert all(i["episodes"] >= reg.MIN_POLICY_EPISODES for i in items)
    assert all(("win_rate" in i) == entry["task"].startswith("smax-") for i in items)


def test_recipe_policy_files_follow_parts_once_each_in_order() -> None:
    assert reg.recipe_policy_files("hopper-3x1-medium-expert-lite") == ["hopper-3x1/medium.policy.msgpack",
                                                                        "hopper-3x1/expert.policy.msgpack"]
    replay = REGISTRY["datasets"]["hopper-3x1-medium-replay"]["recipe"]["policies"]
    assert reg.recipe_policy_files("hopper-3x1-medium-replay") == [p["policy"] for p in replay]
    assert reg.recipe_policy_files("hopper-3x1-expert-eps50-lite") == ["hopper-3x1/expert.policy.msgpack"]
    registry = {"datasets": {"r": {"recipe": {"kind": "rollout", "policy": None}},
                             "m": {"recipe": {"kind": "mix", "parts": ["r", "r"]}}}}
    assert reg.recipe_policy_files("m", registry) == []
    with pytest.raises(OmigaInputError, match="^nope: unknown dataset"):
        reg.recipe_policy_files("nope")


@pytest.mark.parametrize("value, problem", [
    ({"policy": "x"}, "expected a list, got dict"),
    ([item(), item()], "a policy is listed twice"),
    ([item(episodes=31)], "item 0 (hopper-3x1/medium.policy.msgpack): episodes must be an integer >= 32, got 31"),
    ([item(episodes=32.0)], "episodes must be an integer >= 32, got 32.0"),
    ([item(seed=-1)], "seed must be an integer >= 0, got -1"),
    ([item(mean=float("nan"))], "mean must be a finite number, got nan"),
    ([item(mean="700")], "mean must be a finite number, got '700'"),
    ([item(std=-1.0)], "std must be >= 0"),
    ([item(win_rate=1.5)], "win_rate in [0, 1]"),
    ([{k: v for k, v in item().items() if k != "std"}], "item 0: missing std"),
    ([item(return_mean=1.0)], "item 0: unknown return_mean"),
    ([item(policy="")], "policy must be a policy file name"),
    (["hopper-3x1/medium.policy.msgpack"], "item 0: expected an object, got str"),
])
def test_a_bad_field_is_named_with_its_problem(value: Any, problem: str) -> None:
    assert problem in reg.behaviour_policies_problem(value)


def test_good_fields_pass() -> None:
    assert reg.behaviour_policies_problem([]) is None
    assert reg.behaviour_policies_problem([item(), item("b", win_rate=0.5)]) is None


def test_loading_a_registry_with_a_bad_field_stops_with_one_line_naming_file_dataset_and_field(tmp_path: Path) -> None:
    bad = copy.deepcopy(REGISTRY)
    bad["datasets"]["hopper-3x1-medium-lite"][reg.BEHAVIOUR_POLICIES] = [item(std=-2.0)]
    path, error = registry_load_error(tmp_path, bad)
    assert error == (f"{path}: dataset 'hopper-3x1-medium-lite': behaviour_policies: item 0 "
                     "(hopper-3x1/medium.policy.msgpack): std must be >= 0 and win_rate in [0, 1]")
    del bad["datasets"]["hopper-3x1-medium-lite"][reg.BEHAVIOUR_POLICIES]   # absent: not measured yet, loads
    path.write_text(json.dumps(bad))
    assert reg.load_registry(path)["datasets"]["hopper-3x1-medium-lite"]["returns"]


def test_the_best_policy_is_the_highest_mean() -> None:
    assert reg.best_behaviour_policy({reg.BEHAVIOUR_POLICIES: [item("a", 1.0), item("b", 3.0), item("c", 2.0)]})["policy"] == "b"
    assert reg.best_behaviour_policy({}) is None and reg.best_behaviour_policy({reg.BEHAVIOUR_POLICIES: []}) is None


# -------------------------------------------------------------------------------------- the rollouts, for real
def test_mamujoco_noise_free_return_is_the_mean_action_played_by_hand() -> None:
    """Hopper's untrained snapshot falls within a few dozen steps: its episodes from copies 0 and 1 (seeds 5, 6),
    played by hand with the policy's mean action clipped to [-1, 1], return what the script measures, and
    differ from the sampled actions' return."""
    from omiga.behaviour.common import load_policy
    from omiga.envs.mamujoco import MaMuJoCoVecEnv

    policy_file = "hopper-3x1/replay/step_000000000.policy.msgpack"
    data = SCRIPT.noise_free_rollout("hopper-3x1", policy_file, episodes=2, seed=5, num_envs=2)
    policy = load_policy(reg.CHECKPOINT_ROOT / policy_file)
    by_hand = []
    for seed in (5, 6):
        env = MaMuJoCoVecEnv("Hopper", "3x1", 1)
        obs, _, _ = env.reset(seed=seed)
        total, done = 0.0, False
        while not done:
            result = env.step(np.clip(policy.mean_and_std(obs)[0], -1.0, 1.0).astype(np.float32))
            total += float(result.reward[0])
            done = bool(result.terminal[0] or result.truncated[0])
            obs = result.obs
        env.close()
        by_hand.append(total)
    np.testing.assert_allclose(data.episode_returns(), by_hand, rtol=1e-5)
    assert data.episode_lengths.max() < 200
    from omiga.datasets.recipes import rollout

    sampled = rollout("hopper-3x1", policy, 10**9, 5, num_envs=2, episodes=2, episode_order="round-robin")
    assert not np.allclose(sampled.episode_returns(), by_hand)


def test_smax_noise_free_return_takes_the_most_probable_available_action(small_smax_chunks: None) -> None:
    """The greedy rollout's every action is the argmax of the committed policy's logits over the available
    actions; the item records the episodes' win rate; and a sampled rollout acts otherwise."""
    from omiga.behaviour.smax_mappo import load_smax_policy

    policy_file = "smax-corridor-standin/poor.policy.msgpack"   # a feed-forward actor: its logits are per step
    data = SCRIPT.noise_free_rollout("smax-corridor-standin", policy_file, episodes=3, seed=2)
    policy = load_smax_policy(reg.CHECKPOINT_ROOT / policy_file)
    assert not policy.recurrent
    logits = np.asarray(policy.logits(data.obs))
    np.testing.assert_array_equal(data.actions, np.where(data.avail, logits, -np.inf).argmax(axis=-1))
    from omiga.datasets.recipes import smax_rollout

    assert not np.array_equal(smax_rollout("corridor-standin", policy, 3, seed=2).actions[:20], data.actions[:20])
    with pytest.raises(OmigaInputError, match="^greedy: needs a policy"):
        smax_rollout("corridor-standin", None, 3, seed=2, greedy=True)


# ------------------------------------------------------------------------------------------------- the script
@pytest.fixture
def small_registry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The committed registry's Hopper medium / expert / medium-expert lite entries without the field, in a
    temporary registry file with a temporary cards folder."""
    names = ("hopper-3x1-medium-lite", "hopper-3x1-expert-lite", "hopper-3x1-medium-expert-lite")
    small = {"version": REGISTRY["version"], "tasks": {"hopper-3x1": REGISTRY["tasks"]["hopper-3x1"]},
             "datasets": {n: {k: v for k, v in REGISTRY["datasets"][n].items() if k != reg.BEHAVIOUR_POLICIES}
                          for n in names}}
    path = tmp_path / "datasets.json"
    path.write_text(json.dumps(small))
    monkeypatch.setattr(reg, "REGISTRY_FILE", path)
    monkeypatch.setattr(cards, "CARDS_DIR", tmp_path / "cards")
    (tmp_path / "cards").mkdir()
    return path


def test_the_script_rolls_each_policy_out_once_records_resumes_and_forces(small_registry: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[str, str]] = []

    def fake_return(task: str, policy_file: str, episodes: int, seed: int) -> dict[str, Any]:
        calls.append((task, policy_file))
        return item(policy_file, mean=100.0 * len(calls), episodes=episodes, seed=seed)

    monkeypatch.setattr(SCRIPT, "policy_return", fake_return)
    assert SCRIPT.main(["hopper-3x1-medium-lite", "hopper-3x1-medium-expert-lite"]) == 0
    assert calls == [("hopper-3x1", "hopper-3x1/medium.policy.msgpack"), ("hopper-3x1", "hopper-3x1/expert.policy.msgpack")]
    stored = json.loads(small_registry.read_text())["datasets"]
    assert [i["mean"] for i in stored["hopper-3x1-medium-expert-lite"][reg.BEHAVIOUR_POLICIES]] == [100.0, 200.0]
    assert reg.BEHAVIOUR_POLICIES not in stored["hopper-3x1-expert-lite"]
    card = (cards.CARDS_DIR / "hopper-3x1-medium-expert-lite.md").read_text()
    assert "`hopper-3x1/medium.policy.msgpack`: 100.0 ± 5.0" in card and "the best policy's 200.0" in card
    assert "200 ± 5" in (cards.CARDS_DIR / "README.md").read_text()

    assert SCRIPT.main([]) == 0   # only the entry without the field is measured
    assert calls[2:] == [("hopper-3x1", "hopper-3x1/expert.policy.msgpack")]
    assert SCRIPT.main(["hopper-3x1-medium-lite", "--force", "--episodes", "40", "--seed", "3"]) == 0
    (forced,) = json.loads(small_registry.read_text())["datasets"]["hopper-3x1-medium-lite"][reg.BEHAVIOUR_POLICIES]
    assert (forced["mean"], forced["episodes"], forced["seed"]) == (400.0, 40, 3)


def test_the_script_refuses_bad_arguments_in_one_line(small_registry: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = small_registry.read_text()
    for argv, message in ((["hopper-3x1-nope"], "omiga: error: hopper-3x1-nope: unknown dataset (known: "),
                          (["--episodes", "8"], "omiga: error: --episodes: must be >= 32, got 8"),
                          (["--seed", "-1"], "omiga: error: --seed: must be >= 0, got -1")):
        assert SCRIPT.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(message) and err.count("\n") == 1
    assert small_registry.read_text() == before


def test_a_real_measurement_is_recorded(small_registry: Path) -> None:
    """32 noise-free episodes of Hopper's medium policy (a few seconds), stored as the field the registry loads."""
    assert SCRIPT.main(["hopper-3x1-medium-lite"]) == 0
    (measured,) = reg.load_registry()["datasets"]["hopper-3x1-medium-lite"][reg.BEHAVIOUR_POLICIES]
    again = SCRIPT.policy_return("hopper-3x1", "hopper-3x1/medium.policy.msgpack", 32, 0)
    assert measured == again and measured["episodes"] == 32
    assert measured == REGISTRY["datasets"]["hopper-3x1-medium-lite"][reg.BEHAVIOUR_POLICIES][0]


# ------------------------------------------------------------------------------------------ cards and the CLI
def test_cards_show_one_policy_a_few_or_the_spread_of_many() -> None:
    task = REGISTRY["tasks"]["hopper-3x1"]
    base = {k: v for k, v in REGISTRY["datasets"]["hopper-3x1-medium-replay"].items() if k != reg.BEHAVIOUR_POLICIES}
    assert "| behaviour policy's noise-free return | not measured yet" in cards.card_text("x", base, task)
    one = cards.card_text("x", {**base, reg.BEHAVIOUR_POLICIES: [item(mean=776.25)]}, task)
    rand, expert = task["random_return"]["mean"], task["expert_return"]["mean"]
    assert f"| behaviour policy's noise-free return | 776.2 ± 5.0 (normalised {100 * (776.25 - rand) / (expert - rand):.1f}) |" in one
    assert "<details>" not in one and "32 episodes from environment seed 0" in one
    many = [item(f"p{i}", mean=float(m)) for i, m in enumerate((50, 10, 40, 30, 20))]
    text = cards.card_text("x", {**base, reg.BEHAVIOUR_POLICIES: many}, task)
    assert "| best `p0`: 50.0 ± 5.0 (normalised" in text and "; median 30.0, worst 10.0, over 5 policies (each below) |" in text
    details = text.split("<details>")[1].split("</details>")[0]
    assert "Noise-free return of each of the 5 behaviour policies" in details
    assert [line.split(" | ")[0] for line in details.splitlines() if line.startswith("| `")] == [f"| `p{i}`" for i in range(5)]


def test_committed_cards_and_index_show_the_policies() -> None:
    entry = REGISTRY["datasets"]["hopper-3x1-medium-replay"]
    best = reg.best_behaviour_policy(entry)
    card = (REPO / entry["card"]).read_text()
    assert f"best `{best['policy']}`: {best['mean']:.1f} ± {best['std']:.1f}" in card and card.count("| `hopper-3x1/replay/") == len(entry[reg.BEHAVIOUR_POLICIES])
    smax = REGISTRY["datasets"]["smax-6h_vs_8z-good-lite"][reg.BEHAVIOUR_POLICIES][0]
    assert f"{100 * smax['win_rate']:.1f}% won" in (REPO / "docs" / "datasets" / "smax-6h_vs_8z-good-lite.md").read_text()
    index = (REPO / "docs" / "datasets" / "README.md").read_text()
    assert index == _index_text(), "docs/datasets/README.md is stale: run scripts/behaviour/policy_returns.py"


def _index_text() -> str:
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        return cards.write_index(REGISTRY, Path(folder)).read_text()


def test_datasets_list_shows_the_best_policy(run_cli) -> None:
    code, out, _ = run_cli("datasets", "list", "--task", "hopper-3x1")
    assert code == 0 and "policy, noise-free" in out.splitlines()[0]
    for name in ("hopper-3x1-medium-lite", "hopper-3x1-medium-replay"):
        entry = REGISTRY["datasets"][name]
        best, count = reg.best_behaviour_policy(entry), len(entry[reg.BEHAVIOUR_POLICIES])
        (line,) = [line for line in out.splitlines() if line.startswith(name + " ")]
        assert f"{best['mean']:.0f} ± {best['std']:.0f}" + (f" (best of {count})" if count > 1 else "") in line


def test_datasets_info_shows_the_policies_of_a_registry_build_only(run_cli, tmp_path: Path, saved_dataset: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """A file that is the build of a registry entry (its checksum, and its registry name in the metadata) shows the
    entry's policies, one line each where there are several; any other file says it is not a registry build."""
    from omiga.data.format import load_dataset, save_dataset

    code, out, _ = run_cli("datasets", "info", saved_dataset)
    assert code == 0 and "behaviour policy  unknown (not a build of a registry dataset)" in out
    data = load_dataset(saved_dataset)
    data.metadata.extra["registry_name"] = "tiny"
    path = tmp_path / "tiny.h5"
    checksum = save_dataset(data, path)
    policies = [item("t/a.policy.msgpack", 12.5), item("t/b.policy.msgpack", 30.25)]
    registry = {"version": 1, "tasks": {}, "datasets": {"tiny": {"checksum": checksum, reg.BEHAVIOUR_POLICIES: policies}}}

    def info_with(variant: str) -> str:
        """``info`` of the file against ``registry`` as it is now (a file per variant: the registry is cached by
        modification time)."""
        registry_file = tmp_path / f"{variant}.json"
        registry_file.write_text(json.dumps(registry))
        monkeypatch.setattr(reg, "REGISTRY_FILE", registry_file)
        code, out, _ = run_cli("datasets", "info", path)
        assert code == 0
        return out

    assert ("behaviour policy  2 policies, noise-free return over 32 episodes each; best 30.25 ± 5.00 "
            "(t/b.policy.msgpack)\n  t/a.policy.msgpack  12.50 ± 5.00\n  t/b.policy.msgpack  30.25 ± 5.00\n") in info_with("two")
    registry["datasets"]["tiny"][reg.BEHAVIOUR_POLICIES] = policies[:1]
    assert "behaviour policy  t/a.policy.msgpack: noise-free return 12.50 ± 5.00 over 32 episodes\n" in info_with("one")
    del registry["datasets"]["tiny"][reg.BEHAVIOUR_POLICIES]
    assert "behaviour policy  not measured yet for tiny (scripts/behaviour/policy_returns.py)" in info_with("none")
    registry["datasets"]["tiny"]["checksum"] = "0" * 64   # the registry's dataset is another one now
    assert "unknown (not a build of a registry dataset)" in info_with("rebuilt")
