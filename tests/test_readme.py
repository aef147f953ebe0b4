"""The README: short, its links resolve, its optimizer descriptions are the classes' own."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from difftune_torch import optim

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def test_the_readme_is_at_most_150_lines():
    assert len(README.splitlines()) <= 150


def test_every_relative_link_and_image_of_the_readme_exists():
    targets = re.findall(r"\]\(((?!https?:)[^)#\s]+)", README)
    assert targets
    for target in targets:
        assert (ROOT / target).exists(), target


@pytest.mark.parametrize(
    "name", ["LineSearch", "GaussNewton", "LevenbergMarquardt", "AdaptiveLevenbergMarquardt", "BFGS", "DampedBFGS"]
)
def test_the_optimizer_table_copies_each_class_docstrings_first_line(name):
    first_line = getattr(optim, name).__doc__.strip().splitlines()[0]
    row = next(line for line in README.splitlines() if line.startswith("| ") and f"| `{name}` |" in line)
    assert row.rstrip(" |").endswith(first_line), (row, first_line)
