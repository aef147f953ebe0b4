"""The documentation's code runs as written: docs/tutorials/your-own-system.md's Python snippets, from any folder."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def python_snippets(path: Path) -> list[str]:
    """The ```python blocks of a Markdown file, in order."""
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), flags=re.M | re.S)


def test_extending_snippets_run_in_order_from_a_temporary_folder(tmp_path):
    """One script of every snippet, run where only the package (not the repository) is importable:
    no `examples.` import, no reliance on the repository root as the working directory."""
    snippets = python_snippets(ROOT / "docs" / "tutorials" / "your-own-system.md")
    assert len(snippets) >= 8
    for snippet in snippets:
        assert "from examples" not in snippet and "import examples" not in snippet
    script = tmp_path / "walkthrough.py"
    script.write_text("\n\n".join(snippets))
    site = tmp_path / "site"
    site.mkdir()
    (site / "difftune_torch").symlink_to(ROOT / "difftune_torch")  # this checkout's package and nothing else
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, str(script)], cwd=work, env=env, capture_output=True, text=True, timeout=600, check=False
    )
    assert done.returncode == 0, done.stderr[-4000:]
    out = done.stdout
    assert "sensitivity check passed" in out
    assert "SemiImplicitPendulum: RMSE" in out and "Pendulum: RMSE" in out
    assert not (work / "outputs").exists()
