"""Shared fixtures: small synthetic datasets, saved dataset files, and an in-process CLI runner."""

from __future__ import annotations

import os

# XLA's CPU backend at LLVM optimisation level 0 compiles the suite's programs in about half the time, and the
# suite's small networks run fast enough unoptimised; set before JAX starts its backend, and inherited by the
# child processes the tests start (CLI runs, Ray workers). Training outside the tests keeps XLA's default.
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()

from collections.abc import Callable, Iterator  # noqa: E402
from pathlib import Path  # noqa: E402
from types import ModuleType  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

from helpers import JAX_CACHE_DIR, make_synthetic_dataset  # noqa: E402
from omiga.cli.main import main  # noqa: E402
from omiga.data.format import MultiAgentDataset, save_dataset  # noqa: E402

# Most of the suite's time is XLA compiling, and many tests compile the same programs (every contract check
# of an algorithm, both xdist workers): JAX's persistent compilation cache in the checkout's .cache/ turns
# the repeats into loads (about a fifth off a cold run, most of a warm one).
jax.config.update("jax_compilation_cache_dir", str(JAX_CACHE_DIR))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture
def torch() -> ModuleType:
    """PyTorch (the optional ``omiga[torch]`` extra); tests of the SMAC torch files skip without it."""
    return pytest.importorskip("torch")


@pytest.fixture
def continuous_dataset() -> MultiAgentDataset:
    return make_synthetic_dataset(num_agents=3, discrete=False, episodes=5, seed=1)


@pytest.fixture
def discrete_dataset() -> MultiAgentDataset:
    return make_synthetic_dataset(num_agents=4, discrete=True, episodes=5, seed=2)


@pytest.fixture
def saved_dataset(tmp_path: Path, continuous_dataset: MultiAgentDataset) -> Path:
    """A valid omiga dataset file (the continuous synthetic dataset)."""
    path = tmp_path / "synthetic.h5"
    save_dataset(continuous_dataset, path)
    return path


@pytest.fixture
def run_cli(capsys: pytest.CaptureFixture[str]) -> Callable[..., tuple[int, str, str]]:
    """Run ``omiga ARGS...`` in this process; returns (exit code, stdout, stderr)."""

    def run(*args: str | Path) -> tuple[int, str, str]:
        capsys.readouterr()
        code = main([str(arg) for arg in args])
        out, err = capsys.readouterr()
        return code, out, err

    return run


@pytest.fixture(scope="module")
def small_smax_chunks() -> Iterator[None]:
    """SMAX rollouts in chunks of 8 copies (on 5m_vs_6m) instead of about 560. A rollout simulates whole chunks
    (their size fixed by the map, so that episodes do not depend on how many are asked for), so the tests'
    few-episode rollouts cost about 70x less, and a rollout of a few dozen episodes spans several chunks."""
    from omiga.datasets import recipes

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(recipes, "SMAX_CHUNK_BYTES", 4 * 2**20)
        yield
