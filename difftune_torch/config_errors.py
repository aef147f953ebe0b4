"""Hydra's and OmegaConf's composition errors in the runner's own style.

Every config error reads ``config error at '<key>': <what is wrong>``, names the nearest
valid name (``difflib``) and, in parentheses, the valid choices: the presets of a config
group, the keys of a config node, and for a key under ``experiment.controller`` the
controller's gain names. :func:`config_error` turns a composition error into that
:class:`ValueError`; ``compose`` and the command line both raise or print it.
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence

from hydra.errors import HydraException, MissingConfigException, OverrideParseException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

__all__ = ["config_error", "nearest"]

#: What ``optimizer=<a torch.optim name>`` should have been.
CUSTOM_OPTIMIZER = "any torch.optim class: optimizer=custom optimizer._target_=torch.optim.Adam +optimizer.lr=0.05"


def nearest(name: str, choices: Sequence[str]) -> str:
    """``; did you mean 'x'?`` for the closest of ``choices`` (difflib's ratio ≥ 0.6), else ``""``."""
    found = difflib.get_close_matches(name, list(choices), n=1)
    return f"; did you mean '{found[0]}'?" if found else ""


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def _overrides(args: Sequence[str]) -> list[str]:
    """The ``key=value`` overrides among command-line arguments (flags such as ``-m`` left out)."""
    return [a for a in args if "=" in a and not a.startswith("-")]


def _preset_error(error: MissingConfigException) -> str:
    missing = str(getattr(error, "missing_cfg_file", "") or "")
    group, _, name = missing.rpartition("/")
    options = [o for o in (getattr(error, "options", None) or []) if not o.endswith("schema")]
    if not group:  # not a group option (the primary config itself)
        return f"config error at 'defaults': {_first_line(error)}"
    key = group.replace("/", ".")
    message = f"config error at '{key}': no preset '{name}' in configs/{group}/{nearest(name, options)}"
    if key == "optimizer":
        message += f" ({CUSTOM_OPTIMIZER})"
    if options:
        message += f" (available: {', '.join(options)})"
    return message


def _composed_without(overrides: list[str], bad: str) -> DictConfig | None:
    """The configuration of ``overrides`` less those that set ``bad``; None if that fails too."""
    from .builder import compose

    kept = [o for o in overrides if o.lstrip("+~").partition("=")[0] != bad]
    try:
        return compose(*kept)
    except (ValueError, TypeError):
        return None


def _gain_names(node: DictConfig) -> list[str]:
    """The gains (by name, as the controller registers them) of the controller ``node`` builds."""
    from hydra.utils import instantiate

    try:
        controller = instantiate(node)
        return [spec.name for spec in controller.gain_specs]
    except Exception:  # a controller that cannot be built here: its keys alone are listed
        return []


def _key_error(key: str, cause: BaseException, overrides: list[str]) -> str:
    parent, _, leaf = key.rpartition(".")
    cfg = _composed_without(overrides, key)
    node = None if cfg is None else (OmegaConf.select(cfg, parent) if parent else cfg)
    where = f"'{parent}'" if parent else "the run config"
    if not isinstance(node, DictConfig):
        return f"config error at '{key}': {where} has no key '{leaf}' ({_first_line(cause)})"
    keys = [str(k) for k in node.keys() if not str(k).startswith("_")]
    gains = _gain_names(node) if parent == "experiment.controller" and "_target_" in node else []
    others = [k for k in keys if k not in gains]
    message = f"config error at '{key}': {where} has no key '{leaf}'{nearest(leaf, gains + others)}"
    if gains:
        return message + f" (gains: {', '.join(gains)}; other keys: {', '.join(others)})"
    return message + f" (keys: {', '.join(keys)})"


def config_error(error: BaseException, args: Sequence[str] = ()) -> ValueError | None:
    """``error`` (Hydra's or OmegaConf's, from composing ``args``) as the runner's config error.

    None when ``error`` is not a composition error. ``args`` are the overrides (or the whole
    command line; its flags are ignored), used to list the keys a node does have.
    """
    overrides = _overrides(args)
    if isinstance(error, MissingConfigException):
        return ValueError(_preset_error(error))
    if isinstance(error, OverrideParseException):
        return ValueError(f"config error: cannot parse an override: {' '.join(str(error).strip().splitlines()[:2])}")
    if not isinstance(error, HydraException | OmegaConfBaseException):
        return None
    cause = error.__cause__ if isinstance(error.__cause__, OmegaConfBaseException) else error
    key = getattr(cause, "full_key", None)
    if not key:
        return ValueError(f"config error at 'overrides': {_first_line(error)}")
    if isinstance(cause, ConfigKeyError | ConfigAttributeError):
        return ValueError(_key_error(str(key), cause, overrides))
    return ValueError(f"config error at '{key}': {_first_line(cause)}")
