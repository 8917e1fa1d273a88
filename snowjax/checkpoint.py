"""Checkpoints of a rollout: every live member's :class:`snowjax.rollout.Progress`, on disk.

A checkpoint is written atomically (to ``PATH.part``, then renamed) and holds the settings it
belongs to as JSON, so a resume with other settings is refused with the difference named. It
is a Python pickle of host arrays: read only checkpoints that snowjax wrote on this machine.

Example::

    save(path, settings, {0: progress})
    progress = load(path, settings)[0]
"""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

__all__ = ["save", "load", "CheckpointError", "checkpoint_path", "differences"]

FORMAT = "snowjax-checkpoint-1"


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt, foreign or of other settings."""


def checkpoint_path(out) -> Path:
    """Where the checkpoint of the result file ``out`` lives: ``OUT.checkpoint``."""
    out = Path(out)
    return out.with_name(out.name + ".checkpoint")


def differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted names of the entries that differ between two JSON-like dicts."""
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out += differences(x, y, f"{prefix}{k}.")
        elif x != y:
            out.append(f"{prefix}{k}: {x!r} (checkpoint) vs {y!r} (now)")
    return out


def save(path, settings: str, progress: dict, extra: dict | None = None) -> Path:
    """Write ``progress`` ({member: Progress}) with its ``settings`` (JSON) atomically."""
    path = Path(path)
    part = path.with_name(path.name + ".part")
    with open(part, "wb") as f:
        pickle.dump({"format": FORMAT, "settings": settings, "progress": progress,
                     "extra": extra or {}}, f, protocol=pickle.HIGHEST_PROTOCOL)
        f.flush()
        os.fsync(f.fileno())
    os.replace(part, path)
    return path


def load(path, settings: str) -> tuple[dict, dict]:
    """({member: Progress}, extra) of the checkpoint at ``path`` written for ``settings``.

    Raises CheckpointError naming what is wrong (not a checkpoint, corrupt, other settings).
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = pickle.load(f)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as e:  # noqa: BLE001 - any unpickling failure means a corrupt file
        raise CheckpointError(f"{path}: not a readable snowjax checkpoint ({e})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a snowjax checkpoint")
    if data["settings"] != settings:
        diff = differences(json.loads(data["settings"]), json.loads(settings))
        raise CheckpointError(f"{path} belongs to other settings ({'; '.join(diff)}); rerun "
                              "with the same settings, or pass --overwrite to start again")
    return data["progress"], data["extra"]
