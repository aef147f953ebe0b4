"""The README's and docs' paper tables are rendered from results/paper, never edited by hand."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _renderer():
    spec = importlib.util.spec_from_file_location("render_paper_tables", REPO / "scripts" / "render_paper_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_committed_tables_are_the_rendered_results():
    renderer = _renderer()
    differs = renderer.render_all(renderer.RESULTS, write=False)
    assert not differs, (
        f"{[str(p.relative_to(REPO)) for p in differs]} differ from results/paper: "
        f"run python scripts/render_paper_tables.py instead of editing the tables"
    )


def test_every_readme_number_has_a_results_file():
    renderer = _renderer()
    results = renderer.load_results()
    block = renderer.committed_block((REPO / "README.md").read_text(), "readme")
    assert block is not None
    for case in renderer.CASES:
        for method in renderer.METHODS:
            r = results[case].get(method)
            if r is None:
                continue
            assert renderer.fmt(r["final_rmse"]) in block, (case, method)


def test_a_missing_run_is_marked_not_run(tmp_path):
    renderer = _renderer()
    folder = tmp_path / "dubins_circle"
    folder.mkdir()
    run = {
        "final_rmse": 7.85e-5,
        "initial_rmse": 0.0615,
        "iterations": 45,
        "status": "stalled",
        "setup": {"iteration_budget": 100},
        "gains": {"k_p": 1.0, "k_v": 2.0, "k_psi": 3.0, "k_omega": 4.0},
    }
    (folder / "ls_paper.json").write_text(json.dumps(run))
    results = renderer.load_results(tmp_path)
    table = renderer.table1_block(results)
    row = next(line for line in table.splitlines() if line.startswith("| LS"))
    assert "7.85e-05, 45 it., stalled | -7.6 %" in row
    assert row.count("not run") == 2  # the two quadrotor cases
