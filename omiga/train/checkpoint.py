"""Checkpoints that cannot run code when loaded: msgpack of plain arrays and JSON, written atomically.

A checkpoint holds the run description (JSON), the step, every seed's learner state and RNG key, and
the evaluation history, so ``--resume`` continues bit-for-bit (on the same kind of machine, in the same matmul
dtype) and ``omiga eval`` can rebuild the policy without the dataset.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization

from omiga.errors import OmigaInputError
from omiga.fileio import write_atomic

CHECKPOINT_FORMAT = "omiga-checkpoint"
CHECKPOINT_VERSION = 1


def save_checkpoint(path: str | os.PathLike, run: dict[str, Any], step: int, learner_state: Any,
                    train_keys: jax.Array, history: list[dict[str, Any]]) -> None:
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "run": json.dumps(run),
        "step": int(step),
        "learner_state": jax.tree_util.tree_map(np.asarray, serialization.to_state_dict(learner_state)),
        "train_keys": np.asarray(jax.random.key_data(train_keys) if jax.dtypes.issubdtype(train_keys.dtype, jax.dtypes.prng_key) else train_keys),
        "history": json.dumps(history),
    }
    write_atomic(path, serialization.msgpack_serialize(payload))


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The raw checkpoint payload (arrays as numpy, ``run``/``history`` parsed); clear errors otherwise."""
    path = Path(path)
    if not path.exists():
        raise OmigaInputError(path, "no such checkpoint file")
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
    except Exception:
        raise OmigaInputError(path, "not a readable omiga checkpoint (corrupt or truncated)") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise OmigaInputError(path, "not an omiga checkpoint")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise OmigaInputError(path, f"checkpoint version {payload.get('version')} is not supported")
    payload["run"] = json.loads(payload["run"])
    payload["history"] = json.loads(payload["history"])
    return payload


def restore_state(template: Any, state_dict: dict[str, Any], where: str | os.PathLike) -> Any:
    """Fill ``template`` (a state of the same structure, or its shapes: :func:`omiga.train.loop.state_template`)
    from a saved state dict."""
    try:
        restored = serialization.from_state_dict(template, state_dict)
        for saved, fresh in zip(jax.tree_util.tree_leaves(restored), jax.tree_util.tree_leaves(template)):
            if np.shape(saved) != np.shape(fresh):
                raise ValueError(f"shape {np.shape(saved)} != {np.shape(fresh)}")
    except (ValueError, KeyError, TypeError) as error:
        raise OmigaInputError(where, f"checkpoint does not match this learner ({error})") from None
    return jax.tree_util.tree_map(jax.numpy.asarray, restored)
