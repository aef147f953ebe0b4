"""Checkpoints of a tuning run: written atomically after every iteration, read on ``resume=true``."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from .tuner import Tuner

CHECKPOINT_NAME = "checkpoint.pt"
FORMAT_VERSION = 1

#: Keys that may change between the interrupted run and its resumption: the
#: iteration budget (to extend a run), logging, threads, and ``resume`` itself.
RESUMABLE_KEYS = ("iterations", "experiment.iterations", "resume", "logging", "threads")


def config_fingerprint(cfg: DictConfig) -> dict[str, Any]:
    """The resolved configuration, less :data:`RESUMABLE_KEYS`: what a resumed run must share."""
    data = OmegaConf.to_container(cfg, resolve=True)
    data.pop("hydra", None)
    for key in RESUMABLE_KEYS:
        node = data
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.get(part, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            node.pop(leaf, None)
    return data


def _differences(saved: Any, current: Any, prefix: str = "") -> list[str]:
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for key in sorted(set(saved) | set(current), key=str):
            path = f"{prefix}.{key}" if prefix else str(key)
            if key not in saved or key not in current:
                out.append(f"{path} (only in the {'checkpoint' if key in saved else 'new config'})")
            else:
                out.extend(_differences(saved[key], current[key], path))
        return out
    return [] if saved == current else [f"{prefix}: {saved!r} -> {current!r}"]


def save_checkpoint(path: Path, tuner: Tuner, cfg: DictConfig, extras: dict[str, Any] | None = None) -> None:
    """Write ``tuner.state_dict()`` to ``path`` atomically (a temporary file, then ``os.replace``).

    ``extras`` maps names to objects with ``state_dict()`` that the run also
    needs to resume exactly (a noise stream, a recorder of true RMSE).
    """
    payload = {
        "version": FORMAT_VERSION,
        "config": config_fingerprint(cfg),
        "iterations": int(cfg.iterations),  # the run's budget: a resume extends it only when given more
        "tuner": tuner.state_dict(),
        "extras": {name: obj.state_dict() for name, obj in (extras or {}).items()},
    }
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as handle:
        torch.save(payload, handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def saved_budget(path: Path) -> int | None:
    """The iteration budget of the run that wrote the checkpoint ``path`` (None: an older checkpoint)."""
    budget = torch.load(Path(path), map_location="cpu", weights_only=False).get("iterations")
    return None if budget is None else int(budget)


def load_checkpoint(path: Path, cfg: DictConfig, extras: dict[str, Any] | None = None) -> dict[str, Any]:
    """The tuner state saved in ``path``; refuses a checkpoint made with a different configuration.

    Objects in ``extras`` get their saved state back (``load_state_dict``).
    """
    payload = torch.load(Path(path), map_location="cpu", weights_only=False)
    if payload.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"config error at 'resume': {path} has checkpoint format {payload.get('version')!r}, "
            f"expected {FORMAT_VERSION}"
        )
    diff = _differences(payload["config"], config_fingerprint(cfg))
    if diff:
        shown = "; ".join(diff[:5]) + ("; ..." if len(diff) > 5 else "")
        raise ValueError(
            f"config error at 'resume': the checkpoint {path} was made with a different configuration "
            f"({shown}); only {', '.join(RESUMABLE_KEYS)} may change"
        )
    saved_extras = payload.get("extras", {})
    for name, obj in (extras or {}).items():
        if name not in saved_extras:
            raise ValueError(f"config error at 'resume': the checkpoint {path} has no state for {name!r}")
        obj.load_state_dict(saved_extras[name])
    return payload["tuner"]
