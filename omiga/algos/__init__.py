"""Algorithms on one learner interface (:mod:`omiga.algos.base`), looked up by name."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from omiga.algos.base import Batch, Learner, LearnerSpec
from omiga.algos.bc import BC, BCConfig
from omiga.algos.bcq_ma import BcqMa, BcqMaConfig
from omiga.algos.cql_ma import CQLMA, CQLMAConfig
from omiga.algos.icq import Icq, IcqConfig
from omiga.algos.omar import Omar, OmarConfig
from omiga.algos.omiga import Omiga, OmigaConfig
from omiga.config import config_replace
from omiga.errors import OmigaInputError


@dataclass(frozen=True)
class AlgorithmEntry:
    """A registered algorithm: its learner class, config class and the config it starts from."""

    learner: type
    config: type
    defaults: tuple[tuple[str, Any], ...] = ()
    description: str = ""


ALGORITHMS: dict[str, AlgorithmEntry] = {
    "omiga": AlgorithmEntry(Omiga, OmigaConfig, (), "OMIGA (global-to-local implicit value regularisation)"),
    "omiga-w/o-w": AlgorithmEntry(Omiga, OmigaConfig, (("weighting", "none"),), "ablation: no w in the regulariser"),
    "omiga-local-w": AlgorithmEntry(Omiga, OmigaConfig, (("weighting", "local"),), "ablation: w_i from o_i only"),
    "bc": AlgorithmEntry(BC, BCConfig, (), "behaviour cloning of each local policy"),
    "cql-ma": AlgorithmEntry(CQLMA, CQLMAConfig, (), "CQL on local Q_i mixed by a non-negative mixer"),
    "omar": AlgorithmEntry(Omar, OmarConfig, (), "OMAR (independent CQL critics, actor rectified by action search)"),
    "bcq-ma": AlgorithmEntry(BcqMa, BcqMaConfig, (), "BCQ on local Q_i mixed by a non-negative mixer"),
    "icq": AlgorithmEntry(Icq, IcqConfig, (), "ICQ (in-sample softmax-weighted critic, advantage-weighted actor)"),
}
ALIASES = {"omiga-wo-w": "omiga-w/o-w"}


def algorithm_entry(name: str) -> AlgorithmEntry:
    name = ALIASES.get(name, name)
    if name not in ALGORITHMS:
        raise OmigaInputError("--algo", f"unknown algorithm '{name}' (known: {', '.join(ALGORITHMS)})")
    return ALGORITHMS[name]


def make_config(name: str, **overrides: Any) -> Any:
    """The config of algorithm ``name`` with its registered defaults and ``overrides`` applied."""
    entry = algorithm_entry(name)
    return config_replace(entry.config(**dict(entry.defaults)), **overrides)


def requested_compute_dtype(name: str, overrides: dict[str, Any]) -> str | None:
    """The ``compute_dtype`` that ``overrides`` ask algorithm ``name`` for, before 'auto' becomes this machine's
    dtype (None where the config has no such field): what a run asks for, the same on every machine."""
    entry = algorithm_entry(name)
    field = {f.name: f for f in dataclasses.fields(entry.config)}.get("compute_dtype")
    if field is None:
        return None
    return overrides.get("compute_dtype", dict(entry.defaults).get("compute_dtype", field.default))


def make_learner(name: str, spec: LearnerSpec, **overrides: Any) -> Learner:
    """Build algorithm ``name`` for ``spec``; ``overrides`` replace config fields by name."""
    learner = algorithm_entry(name).learner(spec, make_config(name, **overrides))
    learner.registry_name = ALIASES.get(name, name)  # the variant's name, stored with runs
    return learner


__all__ = ["ALGORITHMS", "Batch", "Learner", "LearnerSpec", "make_config", "make_learner", "algorithm_entry",
           "requested_compute_dtype"]
