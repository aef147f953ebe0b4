#!/usr/bin/env python
"""Draw the README's figure: the default run's tracking before and after tuning.

Runs ``python -m difftune_torch``'s default (the Dubins car, LS) through the package's runner
into a temporary folder and copies its ``tracking.png`` to ``docs/figures/tracking.png``:

    python scripts/readme_figure.py
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from difftune_torch import compose
from difftune_torch.runner import run_experiment

FIGURE = Path(__file__).resolve().parent.parent / "docs" / "figures" / "tracking.png"


def main() -> None:
    with tempfile.TemporaryDirectory() as folder:
        cfg = compose("logging.progress=false", "logging.tensorboard=false", "logging.checkpoint=false")
        summary = run_experiment(cfg, Path(folder))
        FIGURE.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(Path(folder) / "tracking.png", FIGURE)
    print(
        f"{FIGURE}: {summary['experiment']} / {summary['optimizer']}, {summary['status']}, "
        f"RMSE {summary['initial_rmse']:.4g} -> {summary['final_rmse']:.4g} {summary['rmse_unit']}"
    )


if __name__ == "__main__":
    main()
