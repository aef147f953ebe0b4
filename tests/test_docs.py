"""The documentation: its code runs as written, and the site builds with ``mkdocs build --strict``."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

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


TUTORIALS = ["tune-the-car.md", "optimizers-in-your-project.md"]


@pytest.mark.parametrize("page", TUTORIALS)
def test_the_tutorials_python_runs_as_written(page, capsys):
    snippets = python_snippets(ROOT / "docs" / "tutorials" / page)
    assert snippets
    for index, snippet in enumerate(snippets):
        exec(compile(snippet, f"docs/tutorials/{page}[python block {index}]", "exec"), {})
        printed = capsys.readouterr().out
        assert printed.strip()
        if "Tuner(" in snippet:
            assert printed.split()[0] in ("converged", "stalled")  # a status word, never a lie about how it stopped


@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None, reason="the docs extra is not installed")
def test_the_site_builds_strict(tmp_path):
    """Every page in the nav, every link, every API page and docstring (a warning fails the build)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NO_MKDOCS_2_WARNING": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    api = (tmp_path / "site" / "reference" / "api" / "runner" / "index.html").read_text()
    assert ":func:`" not in api and ":class:`" not in api  # the Sphinx roles are rendered
    assert 'href="#difftune_torch.config.validate"' in api  # ... as links to the API entries


def test_the_nav_hook_leaves_out_pages_not_in_docs_yet(tmp_path):
    """A nav entry whose file is absent is dropped (and a section left empty with it); the rest is kept."""
    spec = importlib.util.spec_from_file_location("docs_hooks", ROOT / "docs_build" / "hooks.py")
    hooks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hooks)
    (tmp_path / "a.md").write_text("# a")
    nav = [{"Home": "a.md"}, {"Later": [{"B": "b.md"}]}, {"Mixed": [{"A": "a.md"}, {"C": "c.md"}]}]
    assert hooks._present(nav, tmp_path) == [{"Home": "a.md"}, {"Mixed": [{"A": "a.md"}]}]
