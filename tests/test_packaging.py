"""The wheel carries every subpackage and the Hydra configs."""

from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")

ROOT = Path(__file__).resolve().parent.parent


def test_pyproject_lists_every_subpackage_and_ships_the_configs():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(setuptools["packages"])
    found = {".".join(path.parent.relative_to(ROOT).parts) for path in (ROOT / "difftune_torch").rglob("__init__.py")}
    assert found <= listed, f"add to [tool.setuptools] packages: {sorted(found - listed)}"
    assert setuptools["package-dir"]["difftune_torch.configs"] == "configs"
    patterns = setuptools["package-data"]["difftune_torch.configs"]
    depth = max(len(p.relative_to(ROOT / "configs").parts) for p in (ROOT / "configs").rglob("*.yaml"))
    assert depth <= max(p.count("/") + 1 for p in patterns), "package-data patterns miss deeper config folders"


def test_public_surface_is_reexported_from_the_package():
    import difftune_torch

    for name in difftune_torch.__all__:
        assert getattr(difftune_torch, name) is not None, name
    from difftune_torch.rollout import rollout
    from difftune_torch.tuner import Tuner

    assert difftune_torch.rollout is rollout and difftune_torch.Tuner is Tuner
