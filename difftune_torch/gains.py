"""``python -m difftune_torch.gains [KEY=VALUE ...]``: the gains a configured controller tunes.

Composes the run configuration from the same overrides as ``python -m difftune_torch`` (a
preset, or a controller and model of your own given by their ``_target_`` and paths), builds
the controller, and prints one line per gain: its name, shape, bounds and initial value. These
are the names to set as ``experiment.controller.<name>=...`` and the keys of ``results.json``'s
``gains``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import torch
from hydra.utils import instantiate

from .builder import build_experiment, compose
from .config import DTYPES

__all__ = ["gain_table", "main"]


def gain_table(*overrides: str) -> list[str]:
    """One line per gain of the controller that ``overrides`` configure: ``name shape [lower, upper] = value``."""
    cfg = compose(*overrides)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(DTYPES[cfg.dtype])  # the gains in the run's dtype, as the runner builds them
    try:
        if cfg.experiment.get("mujoco") is not None:  # a MuJoCo controller is sized from its model
            controller = build_experiment(cfg).controller
        else:
            controller = instantiate(cfg.experiment.controller)
    except ValueError:
        raise
    except Exception as error:  # instantiate wraps the cause; name the key
        raise ValueError(f"config error at 'experiment.controller': could not build it: {error}") from error
    finally:
        torch.set_default_dtype(previous)
    values = controller.gains_dict()
    lines = [f"{cfg.experiment.name}: {type(controller).__name__}"]
    for spec in controller.gain_specs:
        shape = "scalar" if not spec.shape else "x".join(str(n) for n in spec.shape)
        lines.append(f"  {spec.name:<10} {shape:<7} [{spec.lower:g}, {spec.upper:g}]  initial {values[spec.name]}")
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        print("\n".join(gain_table(*args)))
    except (ValueError, TypeError) as error:
        print(f"difftune: {error}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
