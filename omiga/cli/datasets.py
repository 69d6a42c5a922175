"""``omiga datasets``: inspect dataset files and import the paper's own data releases.

``omiga datasets info FILE`` prints what a dataset holds and its return distribution;
``omiga datasets import --format mamujoco-hdf5|smac-torch SRC OUT`` converts the paper's files.
The dataset factory's sub-commands (build / list / mix) are in :mod:`omiga.cli.datasets_factory`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from omiga.cli.datasets_factory import register_factory
from omiga.cli.options import checked
from omiga.config import PositiveInt
from omiga.data.format import MultiAgentDataset, load_dataset, save_dataset
from omiga.data.importers import FORMATS, import_mamujoco_hdf5, import_smac_torch
from omiga.errors import OmigaInputError

_BLOCKS = " ▏▎▍▌▋▊▉█"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``datasets`` command and its sub-commands."""
    parser = subparsers.add_parser("datasets", help="inspect, import and build offline datasets")
    commands = parser.add_subparsers(dest="datasets_command", required=True)

    info = commands.add_parser("info", help="summarise a dataset file")
    info.add_argument("file", type=Path, help="an omiga dataset (.h5)")
    info.add_argument("--bins", type=checked(PositiveInt), default=20, help="bins of the return histogram (an integer >= 1; default 20)")
    info.set_defaults(func=run_info)

    imp = commands.add_parser("import", help="convert the paper's MuJoCo HDF5 or SMAC torch files, or og-marl's vaults")
    imp.add_argument("--format", required=True, choices=FORMATS, help="layout of SRC")
    imp.add_argument("src", type=Path, help="the paper's file (a directory of episode files for smac-torch; for "
                                            "og-marl-vault a <scenario>.vlt folder or one of its dataset folders)")
    imp.add_argument("out", type=Path, help="omiga dataset file to write")
    imp.add_argument("--scenario", help="task, e.g. Hopper or 5m_vs_6m (MuJoCo: default from the file name; "
                                        "og-marl-vault: og-marl's SOURCE/ENV/SCENARIO, e.g. "
                                        "og_marl/gymnasium_mamujoco/2halfcheetah, default from SRC's folders)")
    imp.add_argument("--agent-conf", help="MaMuJoCo agent layout, e.g. 3x1 (default from the file name)")
    imp.add_argument("--quality", help="quality label, e.g. medium (MuJoCo: default from the file name; "
                                       "og-marl-vault: the dataset's uid, e.g. Good or Medium-Replay)")
    imp.add_argument("--episode-limit", type=checked(PositiveInt),
                     help="time limit (an integer >= 1); episodes of exactly this length count as truncated (MuJoCo default 1000)")
    imp.add_argument("--max-episodes", type=checked(PositiveInt),
                     help="smac-torch and og-marl-vault: import at most this many episodes (an integer >= 1)")
    imp.set_defaults(func=run_import)

    register_factory(commands)


# ------------------------------------------------------------------------------------------- info
def run_info(args: argparse.Namespace) -> int:
    dataset = load_dataset(args.file)
    print("\n".join(describe(dataset, args.file, bins=args.bins)))
    return 0


def describe(dataset: MultiAgentDataset, path: Path, bins: int = 20) -> list[str]:
    """The lines ``omiga datasets info`` prints for ``dataset`` stored at ``path``."""
    meta = dataset.metadata
    lengths = dataset.episode_lengths
    stats = dataset.return_stats()
    kind = "discrete (number of actions)" if dataset.discrete else "continuous"
    rows = [
        ("file", f"{path} ({_size(path.stat().st_size)} on disk)"),
        ("env", meta.env),
        ("scenario", meta.scenario),
        ("agent_conf", meta.agent_conf or "-"),
        ("quality", meta.quality or "-"),
        ("obs_mode", meta.obs_mode),
        ("transitions", f"{dataset.num_transitions:,}"),
        ("episodes", f"{dataset.num_episodes:,} (length mean {lengths.mean():.1f}, min {lengths.min()}, "
                     f"max {lengths.max()}; {int(dataset.terminal.sum())} terminal, {int(dataset.truncated.sum())} truncated)"),
        ("agents", str(dataset.num_agents)),
        ("obs sizes", f"{dataset.obs_sizes.tolist()} (padded to {dataset.obs.shape[2]})"),
        ("state dim", str(dataset.state.shape[1])),
        ("action sizes", f"{dataset.action_sizes.tolist()} {kind}" + (", with action masks" if dataset.avail is not None else "")),
        ("returns", f"mean {stats['mean']:.2f}  std {stats['std']:.2f}  min {stats['min']:.2f}  max {stats['max']:.2f}"),
    ]
    policy, each_policy = behaviour_policy_lines(path, meta.extra.get("registry_name"))
    rows.append(("behaviour policy", policy))
    width = max(len(name) for name, _ in rows)
    lines = [f"{name:<{width}}  {value}" for name, value in rows] + each_policy
    lines.append("return histogram (episodes per bin):")
    lines += return_histogram(dataset.episode_returns(), bins=bins)
    return lines


def behaviour_policy_lines(path: Path, registry_name: str | None) -> tuple[str, list[str]]:
    """``info``'s behaviour-policy row of a dataset file (the noise-free return of its behaviour policies, from the
    registry entry the file is an identical or equivalent build of) and, for several policies, a line per policy."""
    from omiga.datasets import registry as reg

    entry = reg.load_registry()["datasets"].get(registry_name or "")
    if entry is None or reg.build_verdict(path, entry.get("checksum")) == "built":
        return "unknown (not a build of a registry dataset)", []
    items = entry.get(reg.BEHAVIOUR_POLICIES)
    if items is None:
        return f"not measured yet for {registry_name} (scripts/behaviour/policy_returns.py)", []
    if not items:
        return "none (uniform random actions)", []

    def value(item: dict) -> str:
        wins = f", {100 * item['win_rate']:.1f}% won" if "win_rate" in item else ""
        return f"{item['mean']:.2f} ± {item['std']:.2f}{wins}"

    episodes = "/".join(sorted({str(item["episodes"]) for item in items}))
    if len(items) == 1:
        return f"{items[0]['policy']}: noise-free return {value(items[0])} over {episodes} episodes", []
    best = reg.best_behaviour_policy(entry)
    width = max(len(item["policy"]) for item in items)
    return (f"{len(items)} policies, noise-free return over {episodes} episodes each; best {value(best)} "
            f"({best['policy']})", [f"  {item['policy']:<{width}}  {value(item)}" for item in items])


def return_histogram(returns: np.ndarray, bins: int = 20, width: int = 40) -> list[str]:
    """Text histogram of episode returns: one line per bin with its range, a block-character bar and the count."""
    counts, edges = np.histogram(returns, bins=bins)
    peak = max(int(counts.max()), 1)
    decimals = int(np.clip(1 - np.floor(np.log10(edges[1] - edges[0])), 0, 6))  # enough to tell bins apart
    labels = [f"{value:.{decimals}f}" for value in edges]
    label_width = max(len(label) for label in labels)
    lines = []
    for i, count in enumerate(counts):
        eighths = round(8 * width * int(count) / peak)
        bar = "█" * (eighths // 8) + (_BLOCKS[eighths % 8] if eighths % 8 else "")
        lines.append(f"  {labels[i]:>{label_width}} .. {labels[i + 1]:>{label_width}} |{bar:<{width}} {count}")
    return lines


def describe_ends(ends: dict[str, int], limit: int | None,
                  flagged: str = "the paper's loaders counted them as terminal") -> str:
    """How an import's episodes ended (:func:`omiga.data.importers.episode_ends`); ``limit`` is the time limit, None
    when none was known; ``flagged`` says how the source marked time-limit ends."""
    at_limit = (f"{ends['time_limit']:,} at the {limit}-step time limit, imported as truncated ({flagged})"
                if limit else "none at a time limit (no --episode-limit given)")
    cut_off = f"; {ends['cut_off']:,} cut off before their end, truncated" if ends["cut_off"] else ""
    return f"{ends['terminal']:,} terminal; {at_limit}{cut_off}"


def _size(num_bytes: int) -> str:
    """Human-readable file size (``12.3 MB``)."""
    size, unit = float(num_bytes), "B"
    for unit in ("B", "KB", "MB", "GB"):
        if size < 1024 or unit == "GB":
            break
        size /= 1024
    return f"{num_bytes} B" if unit == "B" else f"{size:.1f} {unit}"


# ----------------------------------------------------------------------------------------- import
def run_import(args: argparse.Namespace) -> int:
    if args.src.resolve() == args.out.resolve():
        raise OmigaInputError(args.out, "the output would overwrite the source")
    if args.format == "mamujoco-hdf5":
        if args.max_episodes is not None:
            raise OmigaInputError("--max-episodes", "is only supported with --format smac-torch or og-marl-vault")
        dataset = import_mamujoco_hdf5(args.src, scenario=args.scenario, agent_conf=args.agent_conf,
                                       quality=args.quality,
                                       episode_limit=1000 if args.episode_limit is None else args.episode_limit)
    elif args.agent_conf is not None:
        raise OmigaInputError("--agent-conf", "is only supported with --format mamujoco-hdf5")
    elif args.format == "smac-torch":
        dataset = import_smac_torch(args.src, scenario=args.scenario or "", quality=args.quality or "",
                                    episode_limit=args.episode_limit, max_episodes=args.max_episodes)
    else:
        dataset = _import_og_marl_vault(args)
    checksum = save_dataset(dataset, args.out)
    extra = dataset.metadata.extra
    skipped = extra.get("skipped_episodes", 0)
    # SMAC files carry no time limit of their own: only --episode-limit gives one
    limit = dataset.metadata.episode_limit if args.format != "smac-torch" or args.episode_limit else None
    og_marl = extra.get("og_marl")
    flagged = {} if og_marl is None else {"flagged": f"{og_marl['time_limit_ends_flagged_terminal']:,} of them "
                                                     "flagged terminal in the vault"}
    print(f"wrote {args.out}: {dataset.num_transitions:,} transitions in {dataset.num_episodes:,} episodes "
          f"({describe_ends(extra['episode_ends'], limit, **flagged)}), checksum {checksum[:16]}")
    if skipped:
        print(f"skipped {skipped} episode(s) whose agents' trajectories differ in length")
    for note in [] if og_marl is None else og_marl["notes"]:
        print(f"note: {note}")
    return 0


def _import_og_marl_vault(args: argparse.Namespace) -> MultiAgentDataset:
    """One dataset of an og-marl vault; MaMuJoCo's local views are checked against the adapter's agent sizes."""
    from omiga.data.og_marl import import_og_marl_vault
    from omiga.envs.mamujoco import mamujoco_spec

    def env_sizes(scenario: str, agent_conf: str, agent_obsk: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
        spec = mamujoco_spec(scenario, agent_conf, agent_obsk)
        return spec.obs_sizes, spec.action_sizes

    return import_og_marl_vault(args.src, uid=args.quality, scenario=args.scenario, episode_limit=args.episode_limit,
                                max_episodes=args.max_episodes, env_sizes=env_sizes)
