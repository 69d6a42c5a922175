"""Dataset cards: a markdown page and a return histogram per registry dataset, generated from the
measured registry entry and the built dataset (``scripts/behaviour/make_registry.py`` calls this)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from omiga.datasets import registry as reg
from omiga.fileio import write_atomic

REPO_ROOT = Path(__file__).resolve().parents[2]
CARDS_DIR = REPO_ROOT / "docs" / "datasets"


def histogram_png(returns: np.ndarray, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.0, 2.4), dpi=72)
    ax.hist(returns, bins=40, color="#4477aa")
    ax.set_xlabel("episode return")
    ax.set_ylabel("episodes")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", metadata={"Software": None})
    plt.close(fig)
    write_atomic(path, png.getvalue())


def _table_head(entry: dict[str, Any], how: str, digits: int) -> list[str]:
    """The card table's rows every dataset has, up to the return range (``digits`` decimals for returns)."""
    r, b = entry["returns"], entry.get("behaviour", {})
    return [
        "| field | value |", "|---|---|",
        f"| behaviour algorithm | {b.get('trainer', '-')} |",
        f"| behaviour env steps | {b.get('env_steps', '-')} |",
        f"| behaviour run | {'; '.join(b.get('runs', [])) or '-'} |",
        f"| recipe | {how} |",
        f"| transitions | {entry['transitions']:,} |",
        f"| episodes | {entry['episodes']:,} |",
        f"| return mean ± std | {r['mean']:.{digits}f} ± {r['std']:.{digits}f} |",
        f"| return min / max | {r['min']:.{digits}f} / {r['max']:.{digits}f} |",
    ]


# A dataset with more behaviour policies than this (medium-replay's snapshots) shows their spread in its table and
# each policy in a collapsible table below it.
LISTED_POLICIES = 3


def _policy_name(item: dict[str, Any]) -> str:
    return f"`{item['policy']}`"


def _policy_value(item: dict[str, Any], digits: int, task_refs: dict[str, Any]) -> str:
    """One policy's noise-free return: mean ± std, with the normalised score (MaMuJoCo) or the win rate (SMAX)."""
    text = f"{item['mean']:.{digits}f} ± {item['std']:.{digits}f}"
    if "win_rate" in item:
        return text + f" ({100 * item['win_rate']:.1f}% won)"
    if "expert_return" in task_refs:
        rand, exp = task_refs["random_return"]["mean"], task_refs["expert_return"]["mean"]
        return text + f" (normalised {100.0 * (item['mean'] - rand) / (exp - rand):.1f})"
    return text


def policy_returns_text(entry: dict[str, Any], digits: int, task_refs: dict[str, Any]) -> str:
    """The card table's value of the behaviour policies' noise-free returns: each policy, or for more than
    :data:`LISTED_POLICIES` the best, median and worst of them."""
    items = entry.get(reg.BEHAVIOUR_POLICIES)
    if items is None:
        return "not measured yet (`scripts/behaviour/policy_returns.py`)"
    if not items:
        return "- (no policy file: uniform random actions)"
    if len(items) == 1:
        return _policy_value(items[0], digits, task_refs)
    if len(items) <= LISTED_POLICIES:
        return "; ".join(f"{_policy_name(i)}: {_policy_value(i, digits, task_refs)}" for i in items)
    ranked = sorted(items, key=lambda i: i["mean"])
    best, median, worst = ranked[-1], ranked[(len(ranked) - 1) // 2], ranked[0]
    return (f"best {_policy_name(best)}: {_policy_value(best, digits, task_refs)}; median {median['mean']:.{digits}f}, "
            f"worst {worst['mean']:.{digits}f}, over {len(items)} policies (each below)")


def _policy_lines(entry: dict[str, Any], digits: int, task_refs: dict[str, Any]) -> list[str]:
    """What the card says under its table about the behaviour policies' noise-free returns: how they were measured,
    and each policy in a collapsible table where the table row gives only their spread."""
    items = entry.get(reg.BEHAVIOUR_POLICIES)
    if not items:
        return []
    acting = ("its most probable available action" if "win_rate" in items[0]
              else "its Gaussian policy's mean action, clipped to [-1, 1]")
    best = reg.best_behaviour_policy(entry)
    episodes = sorted({i["episodes"] for i in items})
    seeds = sorted({i["seed"] for i in items})
    lines = [f"Noise-free return of a behaviour policy: each agent takes {acting}, instead of the sampled action "
             f"the data holds; {' / '.join(map(str, episodes))} episodes from environment seed "
             f"{' / '.join(map(str, seeds))} in the dataset's environment (`scripts/behaviour/policy_returns.py`). "
             f"The data's mean return is {entry['returns']['mean']:.{digits}f}, the best policy's "
             f"{best['mean']:.{digits}f}.", ""]
    if len(items) > LISTED_POLICIES:
        lines += [f"<details><summary>Noise-free return of each of the {len(items)} behaviour policies</summary>", "",
                  "| policy | episodes | return mean ± std |", "|---|---:|---:|",
                  *(f"| {_policy_name(i)} | {i['episodes']} | {_policy_value(i, digits, task_refs)} |" for i in items),
                  "", "</details>", ""]
    return lines


def _table_tail(entry: dict[str, Any]) -> list[str]:
    """The card table's last rows every dataset has: episode ends, checksum and build time."""
    return [
        f"| terminal / truncated episode ends | {entry['terminals']} / {entry['truncations']} |",
        f"| checksum (SHA-256 of the arrays) | `{entry['checksum']}` |",
        f"| build time (shared 2-core machine, under load) | {entry['build_seconds']:.0f} s |",
    ]


HEADROOM_OPTIONS = ("random_action_prob", "noise")
"""The rollout options of the datasets with headroom (issue 55 item 3), which ``scripts/behaviour/make_headroom.py``
generates: an expert's noise-free action replaced at random, or with noise correlated in time added."""
HEADROOM_BC_SHARE = 0.8
"""A dataset with headroom is accepted where BC returns at most this share of its best behaviour policy's noise-free
return (issue 55: at least 20% below it)."""


def _is_headroom(recipe: dict[str, Any]) -> bool:
    return recipe["kind"] == "rollout" and any(option in recipe for option in HEADROOM_OPTIONS)


def _headroom_lines(name: str, entry: dict[str, Any]) -> list[str]:
    """A headroom dataset's measured acceptance: the ``headroom`` suite's final returns on its lite size, which the
    generator copied into the entry from the run records (``benchmark``), against its best behaviour policy's
    noise-free return and the data's."""
    lines = ["## Measured: BC against the best behaviour policy", ""]
    bench, best = entry.get("benchmark"), reg.best_behaviour_policy(entry)
    if bench is None or best is None:
        return lines + ["Not measured yet: `scripts/behaviour/policy_returns.py`, `omiga bench headroom --algos bc`, then "
                        "`scripts/behaviour/make_headroom.py TASK --no-build`.", ""]
    share = lambda value: f"{100 * value / best['mean']:.0f}%"
    cells = bench["cells"]
    size = " (this dataset's lite size)" if bench["dataset"] != name else ""
    lines += [f"Final evaluation of the `{bench['suite']}` suite's {bench['protocol']} protocol on `{bench['dataset']}`"
              f"{size}: {cells[0]['eval_episodes']} episodes per seed, deterministic actions, mean ± std over seeds "
              f"(sample std); run records under `results/records/{bench['suite']}/{bench['protocol']}/{bench['dataset']}/`.",
              "", "| | steps | seeds | return mean ± std | share of the best behaviour policy's return |",
              "|---|---:|---:|---:|---:|",
              f"| best behaviour policy (`{best['policy']}`), noise-free | | | {best['mean']:.1f} ± {best['std']:.1f} | 100% |",
              f"| the data | | | {entry['returns']['mean']:.1f} ± {entry['returns']['std']:.1f} | "
              f"{share(entry['returns']['mean'])} |",
              *(f"| {c['label']} | {c['steps']:,} | {len(c['returns'])} | {c['mean']:.1f} ± {c['std']:.1f} | "
                f"{share(c['mean'])} |" for c in cells), ""]
    bc = next((c for c in cells if c["algo"] == "bc"), None)
    if bc is not None:
        met = bc["mean"] <= HEADROOM_BC_SHARE * best["mean"]
        lines += [f"Acceptance (issue 55: BC at least {100 * (1 - HEADROOM_BC_SHARE):.0f}% below the best behaviour "
                  f"policy, over {len(bc['returns'])} seeds): **{'met' if met else 'not met'}**, BC returns "
                  f"{share(bc['mean'])} of it.", ""]
    return lines


def card_markdown(name: str, entry: dict[str, Any], task_refs: dict[str, Any], histogram_name: str) -> str:
    r = entry["returns"]
    rand, exp = task_refs["random_return"], task_refs["expert_return"]
    norm = 100.0 * (r["mean"] - rand["mean"]) / (exp["mean"] - rand["mean"])
    recipe = entry["recipe"]
    if recipe["kind"] == "rollout":
        how = f"{recipe['transitions']:,} transitions (whole episodes) of `{recipe['policy']}`, seed {recipe['seed']}"
        if "random_action_prob" in recipe:
            how += (f"; every agent plays the policy's noise-free mean action, replaced with probability "
                    f"{recipe['random_action_prob']} by a uniform random action")
        if "noise" in recipe:
            from omiga.datasets.recipes import action_noise

            noise = action_noise(recipe["noise"])
            how += (f"; every agent plays the policy's noise-free mean action plus Ornstein-Uhlenbeck noise on every "
                    f"action entry (theta {noise.theta:g}, sigma {noise.sigma:g}: stationary std "
                    f"{noise.stationary_std:.2f}, correlation {1 - noise.theta:.2f} from one step to the next), at 0 "
                    "when each episode starts, clipped to [-1, 1]")
    elif recipe["kind"] == "replay":
        how = (f"{recipe['transitions']:,} transitions from {len(recipe['policies'])} policies along the training path up to "
               f"the medium policy, each in proportion to the training steps it collected, seed {recipe['seed']}")
    else:
        how = " + ".join(f"`{p}`" for p in recipe["parts"]) + " (episode-wise concatenation)"
    target = entry.get("target_return")
    lines = [
        f"# {name}",
        "",
        f"*Generated by `scripts/behaviour/{'make_headroom.py' if _is_headroom(recipe) else 'make_registry.py'}` and "
        "`policy_returns.py` from measured results; do not edit by hand.*",
        "",
        f"MaMuJoCo v1 **{task_refs['scenario']} {task_refs['agent_conf']}** ({task_refs['num_agents']} agents, local observations "
        f"with `agent_obsk=1`, episode limit {task_refs['episode_limit']}), quality **{entry['quality']}**, size **{entry['size']}**.",
        "",
        *_table_head(entry, how, digits=1),
        f"| behaviour policy's noise-free return | {policy_returns_text(entry, 1, task_refs)} |",
        f"| target return (paper's dataset) | {target if target is not None else '-'} |",
        f"| normalised score of the mean | {norm:.1f} |",
        *_table_tail(entry),
        "",
        *_policy_lines(entry, 1, task_refs),
        *(_headroom_lines(name, entry) if _is_headroom(recipe) else []),
        f"![return histogram]({histogram_name})",
        "",
        "## Normalisation references",
        "",
        f"Normalised score = 100 (R - R_random) / (R_expert - R_random), with R_random = {rand['mean']:.1f} "
        f"(uniform random actions, {rand['episodes']} episodes, std {rand['std']:.1f}) and R_expert = {exp['mean']:.1f} "
        f"(the `{task_refs['task']}-expert` dataset's mean return, {exp['episodes']} episodes, std {exp['std']:.1f}), "
        "both measured in this environment (`omiga.datasets.registry.normalised_score`).",
        "",
        "## Rebuild",
        "",
        "```",
        f"omiga datasets build {name}",
        "```",
        "",
        "Stored: `state` = MaMuJoCo global state, `obs` = per-agent local observations (zero-padded), `actions` = the "
        f"{'played' if _is_headroom(recipe) else 'sampled'} action clipped to [-1, 1], `terminal` and `truncated` (time "
        "limit) apart.",
        "",
    ]
    return "\n".join(lines)


# the behaviour run's PPO settings a SMAX card lists, in this order: (config key, how the value is written)
_RUN_SETTINGS = (("lr", "lr {:g}"), ("lr_final_frac", "annealed to {:g} of it"), ("clip", "clip {:g}"),
                 ("entropy_coef", "entropy {:g}"), ("max_grad_norm", "grad clip {:g}"), ("epochs", "{} epochs"),
                 ("minibatches", "{} minibatches"), ("num_envs", "{} envs"), ("rollout_len", "{} steps per rollout"),
                 ("actor", "{} actor"), ("gru_hidden", "GRU {}"), ("critic_input", "critic on the {}"),
                 ("orthogonal_init", "orthogonal init {}"), ("value_clip", "value clip {}"), ("value_norm", "value norm {}"))


def smax_run_settings(task: str) -> str:
    """The SMAX behaviour run's PPO settings, from the config its selection record keeps
    (``omiga/registry/checkpoints/<task>/selection.json``); "-" without one."""
    import json

    path = reg.CHECKPOINT_ROOT / task / "selection.json"
    selection = json.loads(path.read_text()) if path.exists() else {}
    config = selection.get("config", {})
    if config.get("actor", "mlp") != "gru":
        config = {k: v for k, v in config.items() if k != "gru_hidden"}
    settings = ", ".join(text.format(config[key]) for key, text in _RUN_SETTINGS if key in config) or "-"
    if selection.get("rescored"):
        settings += " (trained on SMAX's own reward; its policies selected again under SMAC's reward)"
    return settings


def smax_card_markdown(name: str, entry: dict[str, Any], task_refs: dict[str, Any], histogram_name: str) -> str:
    """The card of a SMAX dataset: returns on SMAC's 20-point scale and the win rate (no normalised score)."""
    recipe = entry["recipe"]
    if recipe["kind"] == "smax-rollout":
        policy = f"`{recipe['policy']}`" if recipe["policy"] else "uniformly random available actions"
        how = f"{recipe['episodes']:,} episodes of {policy}, one per environment copy, seed {recipe['seed']}"
    else:
        how = (" + ".join(f"`{p}`" for p in recipe["parts"])
               + (f" (the leading {recipe['fraction']:.0%} of each, by transitions)" if recipe["kind"] == "mix" else ""))
    standin = (f" It is a **stand-in** for SMAC's {task_refs['smac_map']}, which SMAX cannot rebuild (docs/smax.md)."
               if task_refs.get("standin") else "")
    lines = [
        f"# {name}", "",
        "*Generated by `scripts/behaviour/make_smax_registry.py` and `policy_returns.py` from measured results; do not "
        "edit by hand.*", "",
        f"JaxMARL SMAX map **{task_refs['scenario']}** ({task_refs['num_agents']} agents against SMAX's heuristic enemy, "
        f"episode limit {task_refs['episode_limit']}, SMAC's reward: a won episode returns 20), quality "
        f"**{entry['quality']}**, size **{entry['size']}**.{standin}", "",
        *_table_head(entry, how, digits=2),
        f"| behaviour policy's noise-free return | {policy_returns_text(entry, 2, task_refs)} |",
        f"| behaviour run settings | {smax_run_settings(entry['task'])} |",
        f"| win rate | {100 * entry['win_rate']:.1f}% |",
        f"| target return (paper's dataset) | {entry.get('target_return') if entry.get('target_return') is not None else '-'} |",
        *_table_tail(entry), "",
        *_policy_lines(entry, 2, task_refs),
        f"![return histogram]({histogram_name})", "",
        f"Training curve of the behaviour run, the chosen policies marked: ![training]({entry['task']}_training.png)", "",
        f"Uniformly random available actions return {task_refs['random_return']['mean']:.2f} "
        f"(± {task_refs['random_return']['std']:.2f}, {task_refs['random_return']['episodes']} episodes) on this map.", "",
        "## Rebuild", "", "```", f"omiga datasets build {name}", "```", "",
        "Stored: `state` = SMAX's world state, `obs` = per-agent unit-list observations, `actions` = the sampled "
        "discrete action, `avail` = the available-action masks, `terminal` (a team wiped out) and `truncated` "
        "(episode limit) apart; `metadata.extra.episode_won` says which episodes were won.", "",
    ]
    return "\n".join(lines)


def _strategy_mix(recipe: dict[str, Any]) -> str:
    return ", ".join(f"{'uniform random actions' if item['policy'] is None else '`' + item['policy'] + '`'} "
                     f"{100 * item['fraction']:.0f}%" for item in recipe["policies"])


def polygame_card_markdown(name: str, entry: dict[str, Any], task_refs: dict[str, Any], histogram_name: str) -> str:
    """The card of a diagnostic-game dataset: the game's known optimum, what the data's per-round mean actions score
    (what BC and filtered BC converge to), the strategies' noise-free returns, and the measured results of the ``diagnostic`` suite that
    the generator copied into the entry from its run records (``benchmark``)."""
    from omiga.envs.polygame import game_of

    game = game_of(task_refs["scenario"])
    recipe, r = entry["recipe"], entry["returns"]
    rand, opt = task_refs["random_return"], task_refs["expert_return"]
    score = lambda value: 100.0 * (value - rand["mean"]) / (opt["mean"] - rand["mean"])
    means = {cloner: np.asarray(rounds) for cloner, rounds in entry["mean_actions"].items()}   # [H, N, A] each
    mean_return = {cloner: float(game.reward(rounds).sum()) for cloner, rounds in means.items()}
    best = reg.best_behaviour_policy(entry)
    rounds = "1 round" if game.horizon == 1 else f"{game.horizon} rounds"
    lines = [
        f"# {name}", "",
        "*Generated by `scripts/behaviour/make_polygame_registry.py` from the game, the built dataset and the "
        "`diagnostic` suite's run records; do not edit by hand.*", "",
        f"The diagnostic cooperative game **{task_refs['scenario']}** ({game.num_agents} agents, each acting in "
        f"[-1, 1]{'' if game.action_dim == 1 else f'^{game.action_dim}'}, {rounds} per episode; peaks A at {game.centres[0]:+g} (height "
        f"{game.heights[0]:g}) and B at {game.centres[1]:+g} (height {game.heights[1]:g}), radius {game.radius:g}: "
        "[diagnostic-game.md](diagnostic-game.md)), quality "
        f"**{entry['quality']}**, size **{entry['size']}**.", "",
        "| field | value |", "|---|---|",
        f"| behaviour | at every step, each episode draws one joint strategy: {_strategy_mix(recipe)}; Gaussian noise "
        f"of std {recipe['noise_std']:g} on every action entry, clipped to [-1, 1] |",
        f"| recipe | {recipe['episodes']:,} episodes, seed {recipe['seed']} |",
        f"| transitions | {entry['transitions']:,} |",
        f"| episodes | {entry['episodes']:,} |",
        f"| return mean ± std | {r['mean']:.3f} ± {r['std']:.3f} |",
        f"| return min / max | {r['min']:.3f} / {r['max']:.3f} |",
        f"| known optimum | {opt['mean']:.3f} (every agent at peak A, every round) |",
        f"| behaviour strategies' noise-free returns | {policy_returns_text(entry, 3, {})} |",
        f"| data's mean action per agent | {', '.join(f'{x:+.4f}' for x in means['bc'].mean(axis=0).reshape(-1))} |",
        f"| return of the data's mean action in each round (what BC converges to) | {mean_return['bc']:.3f} |",
        f"| the same over the top 10% of episodes by return (what bc-top10 converges to) | {mean_return['bc-top10']:.3f} |",
        f"| normalised score of the data's mean return | {score(r['mean']):.1f} |",
        *_table_tail(entry), "",
    ]
    if len(entry.get(reg.BEHAVIOUR_POLICIES) or ()) > LISTED_POLICIES:
        lines += [f"<details><summary>Noise-free return of each of the {len(entry[reg.BEHAVIOUR_POLICIES])} "
                  "strategies</summary>", "", "| strategy | episodes | return mean ± std |", "|---|---:|---:|",
                  *(f"| {_policy_name(i)} | {i['episodes']} | {i['mean']:.3f} ± {i['std']:.3f} |"
                    for i in entry[reg.BEHAVIOUR_POLICIES]), "", "</details>", ""]
    bench = entry.get("benchmark")
    lines += ["## Measured: BC, filtered BC and OMIGA against the optimum", ""]
    if bench is None and entry["size"] == "lite":
        full = name.removesuffix("-lite")
        lines += [f"The `diagnostic` suite trains on the full size, [{full}]({full}.md); this lite size is for quick "
                  "checks.", ""]
    elif bench is None:
        lines += ["Not measured yet: `omiga bench diagnostic`, then `scripts/behaviour/make_polygame_registry.py`.", ""]
    else:
        lines += [f"Final evaluation of the `{bench['suite']}` suite's {bench['protocol']} protocol (its run records "
                  f"under `results/records/{bench['suite']}/{bench['protocol']}/{name}/`): deterministic actions, "
                  "mean ± std over seeds (sample std).", "",
                  "| | steps | seeds | return mean ± std | normalised | share of the optimum |", "|---|---:|---:|---:|---:|---:|",
                  f"| known optimum | | | {opt['mean']:.3f} | 100.0 | 100% |",
                  f"| best behaviour strategy (`{best['policy']}`), noise-free | | | {best['mean']:.3f} | "
                  f"{score(best['mean']):.1f} | {100 * best['mean'] / opt['mean']:.0f}% |",
                  f"| the data | | | {r['mean']:.3f} | {score(r['mean']):.1f} | {100 * r['mean'] / opt['mean']:.0f}% |",
                  *(f"| {cell['label']} | {cell['steps']:,} | {len(cell['returns'])} | {cell['mean']:.3f} ± "
                    f"{cell['std']:.3f} | {score(cell['mean']):.1f} | {100 * cell['mean'] / opt['mean']:.0f}% |"
                    for cell in bench["cells"]), ""]
        bc = next((cell for cell in bench["cells"] if cell["label"] == "bc"), None)
        if bc is not None:
            met = bc["mean"] <= 0.8 * best["mean"]
            lines += [f"Acceptance (issue 55: BC at least 20% below the best behaviour policy, over "
                      f"{len(bc['returns'])} seeds): **{'met' if met else 'not met'}**, BC returns "
                      f"{100 * bc['mean'] / best['mean']:.0f}% of it.", ""]
    lines += [
        f"![return histogram]({histogram_name})", "",
        "## Normalisation references", "",
        f"Normalised score = 100 (R - R_random) / (R_opt - R_random), with R_random = {rand['mean']:.3f} (uniform random "
        f"actions, {rand['episodes']:,} episodes, std {rand['std']:.3f}) and R_opt = {opt['mean']:.3f}, the game's "
        "known optimum (`omiga.datasets.registry.normalised_score`).", "",
        "## Rebuild", "", "```", f"omiga datasets build {name}", "```", "",
        "Stored: `state` and each agent's `obs` = the elapsed fraction of the episode t / H, `actions` = the played "
        "(noisy, clipped) actions, `terminal` at the end of every episode's last round; "
        "`metadata.extra.strategy_steps` counts the steps each strategy was drawn.", "",
    ]
    return "\n".join(lines)


def histogram_name(name: str) -> str:
    return f"{name}_returns.png"


def card_text(name: str, entry: dict[str, Any], task_refs: dict[str, Any]) -> str:
    """The card of one registry dataset, MaMuJoCo, SMAX or the diagnostic game by its task."""
    markdown = {"smax": smax_card_markdown, "polygame": polygame_card_markdown}.get(task_refs.get("env"), card_markdown)
    return markdown(name, entry, task_refs, histogram_name(name))


def write_card(name: str, entry: dict[str, Any], task_refs: dict[str, Any], returns: np.ndarray,
               cards_dir: Path | None = None) -> Path:
    cards_dir = Path(cards_dir) if cards_dir else CARDS_DIR
    histogram_png(returns, cards_dir / histogram_name(name), f"{name}: {len(returns)} episodes")
    return write_card_text(name, entry, task_refs, cards_dir)


def write_card_text(name: str, entry: dict[str, Any], task_refs: dict[str, Any], cards_dir: Path | None = None) -> Path:
    """Write a card's markdown alone (its histogram stays as it is: the data have not changed)."""
    path = (Path(cards_dir) if cards_dir else CARDS_DIR) / f"{name}.md"
    write_atomic(path, card_text(name, entry, task_refs).encode())
    return path


# The index's account of build verification (omiga.datasets.verification): what is compared, and the measurements
# the design rests on.
VERIFICATION = """## Verification

`omiga datasets build` checks every rebuild against the registry, with no variable to set, in two steps.

1. **Identical build**: the SHA-256 of the arrays is the registry's `checksum`. This is the fast, common case.
2. **Equivalent build** ("differs from the registry's checksum in last bits, within tolerance"): the entry's
   `fingerprint` is reproduced. Its exact part, a SHA-256 over everything that does not depend on float
   rounding, must be the same: every array's name, dtype and shape, the episode lengths, the terminal and
   truncated flags, discrete actions, available-action masks, agent sizes and the metadata (recipe, which
   SMAX episodes were won). Each float array's mean, standard deviation, minimum, 1st / 50th / 99th
   percentile and maximum must lie within 1e-5 x (|value| + the array's std) of the stored ones, and every
   episode's return within 1e-4 of the stored one, relative (at least 1). The file is kept and used
   as the cached dataset, marked as equivalent to the registry's checksum.

Anything else (a tampered file, another recipe, seed or policy) is refused: the rebuild is kept as
`<name>.unverified.h5`, the message names what differs, and `--no-verify` accepts it. The tolerances are
far above the last-bit noise measured below (1e-7 relative and less) and far below what a different
dataset changes; a local change smaller than them (one observation nudged by 1e-3) is not seen by the
statistics, which is why everything discrete is compared exactly and every episode's return on its own.
`scripts/behaviour/fingerprint_registry.py` records the fingerprint of an entry from a build whose checksum is
the registry's; `make_registry.py` and `make_smax_registry.py` record it for the entries they generate. Every
SMAX entry has one (a test checks it); a MaMuJoCo entry without one (so far the four full Ant datasets, whose builds
take 20 to 45 minutes each, until the script has run for them) verifies by its checksum only: MaMuJoCo rollouts run in
numpy and MuJoCo, not in XLA, and their checksums have matched on AVX2-only and AVX-512 CPUs alike.

Why, measured on an AMD EPYC with AVX-512 (XLA on CPU compiles for the CPU's instruction set, so SMAX rollouts
built on one CPU differ in their last bits on another):

- `smax-6h_vs_8z-good-lite` with `XLA_FLAGS=--xla_cpu_max_isa=AVX2` is bit-identical to the default build
  (XLA prefers 256-bit vectors on AVX-512 too); with `AVX` or `SSE4_2` its checksum differs: 1,023 of 624,288
  state floats and 3,630 of 3,990,984 observation floats, by at most 5.6e-7; actions, available actions,
  rewards and episode ends are identical. It verifies as equivalent
  (`tests/test_build_verification.py` rebuilds a lite SMAX dataset both ways and verifies both).
- MaMuJoCo with mujoco 4.2.0 instead of the registry's 4.0.1: `hopper-3x1-medium-lite` differs in 1 state
  and 3 observation floats of 3.8M, by 4.5e-13 (equivalent), but `halfcheetah-6x1-medium-lite` diverges
  (HalfCheetah's contacts are chaotic): 4.9M of 5.4M observation floats differ and episode returns by up to
  1,725 (mean 1,170 against 1,247). That is another dataset, so the package pins `mujoco==4.0.1`
  (pyproject.toml): a tolerance wide enough to pass it would pass a different dataset too.
"""


def write_index(registry: dict[str, Any], cards_dir: Path | None = None) -> Path:
    cards_dir = Path(cards_dir) if cards_dir else CARDS_DIR
    lines = ["# Datasets", "", "*Generated by `scripts/behaviour/make_registry.py`, `make_smax_registry.py`, "
             "`make_polygame_registry.py` and `policy_returns.py`; do not edit by hand.*", "",
             "| dataset | behaviour | transitions | episodes | return mean ± std | win rate | best behaviour policy, noise-free "
             "| target |", "|---|---|---|---|---|---|---|---|"]
    for name in sorted(registry["datasets"]):
        e = registry["datasets"][name]
        b = e.get("behaviour", {})
        digits = reg.return_digits(e, registry)
        wins = f"{100 * e['win_rate']:.0f}%" if "win_rate" in e else "-"
        best = reg.best_behaviour_policy(e)
        policy = "-" if best is None else f"{best['mean']:.{digits}f} ± {best['std']:.{digits}f}"
        lines.append(f"| [{name}]({name}.md) | {b.get('trainer', '-')} @ {b.get('env_steps', '-')} | {e['transitions']:,} | "
                     f"{e['episodes']:,} | {e['returns']['mean']:.{digits}f} ± {e['returns']['std']:.{digits}f} | {wins} | "
                     f"{policy} | {e.get('target_return') or '-'} |")
    lines += ["", "Mixed datasets (half of each of two qualities): `omiga datasets mix <task>-<a> <task>-<b>`.",
              "How the datasets and behaviour policies are made: [BEHAVIOUR.md](BEHAVIOUR.md).",
              "og-marl's datasets (flashbax Vaults, OMIGA's own among them), where to download them, how they map onto "
              "omiga's tasks and which published numbers to compare with: [og-marl.md](og-marl.md).",
              "The diagnostic cooperative game (`polygame-*`: continuous actions, a known optimum, a data mean that "
              "scores 0), its datasets and what BC, filtered BC and OMIGA score on them: "
              "[diagnostic-game.md](diagnostic-game.md).", "",
              *VERIFICATION.splitlines()]
    path = cards_dir / "README.md"
    write_atomic(path, "\n".join(lines).encode())
    return path
