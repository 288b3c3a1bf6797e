"""Checkpoints that a run resumes from, loaded safely (``torch.load(weights_only=True)``).

A checkpoint holds plain tensors, numbers and strings only: the models' and optimisers'
state, the frame count, the RNG states and the run's config as JSON. Loading never
unpickles code, and a checkpoint of another format version, or of a config whose networks
or task differ, is refused with a message that says what differs.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

import mamecs

FORMAT = "mamecs-checkpoint"
FORMAT_VERSION = 1
# Config entries that fix the shapes of the networks and the task they were trained on.
ARCHITECTURE_KEYS = (
    ("env", "preset"),
    ("env", "overrides"),
    ("algorithm", "name"),
    ("critic",),
    ("policy",),
)
# Entries within those that change how the networks compute, not what they are: a run may
# resume under another value.
RUNTIME_KEYS = (("critic", "precision"),)


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: unreadable, another version, or another config."""


def save_checkpoint(path: str | Path, payload: dict[str, Any], config: dict[str, Any]) -> Path:
    """Writes ``payload`` (state dicts, counters) with ``config`` atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "mamecs_version": mamecs.__version__,
        "config_json": json.dumps(config, sort_keys=True),
        **payload,
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(record, tmp)
    os.replace(tmp, path)  # an interrupted save never leaves a half-written checkpoint
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Reads a checkpoint written by ``save_checkpoint``; adds its config as ``"config"``."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        record = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # pickle errors, truncated files, foreign objects
        raise CheckpointError(f"{path} is not a readable MAMECS checkpoint: {err}") from err
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a MAMECS checkpoint")
    if record.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format {record.get('format_version')!r} "
            f"(written by mamecs {record.get('mamecs_version')}); this mamecs "
            f"({mamecs.__version__}) reads format {FORMAT_VERSION}"
        )
    record["config"] = json.loads(record.pop("config_json"))
    return record


def _lookup(config: dict[str, Any], key: tuple[str, ...]) -> Any:
    value: Any = config
    for part in key:
        value = value.get(part) if isinstance(value, dict) else None
    if isinstance(value, dict):
        runtime = {k[-1] for k in RUNTIME_KEYS if k[:-1] == key}
        value = {name: entry for name, entry in value.items() if name not in runtime}
    return value


def check_compatible(saved: dict[str, Any], current: dict[str, Any]) -> None:
    """Refuses a checkpoint whose networks or task differ from the current config's."""
    differences = []
    for key in ARCHITECTURE_KEYS:
        old, new = _lookup(saved, key), _lookup(current, key)
        if old != new:
            differences.append(f"{'.'.join(key)}: checkpoint has {old!r}, config has {new!r}")
    if differences:
        raise CheckpointError(
            "checkpoint was trained with a different config:\n  " + "\n  ".join(differences)
        )
