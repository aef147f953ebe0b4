"""The dogleg subclass shown in docs/reference/optimizers.md, run exactly as it stands there."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

from difftune_torch import optim
from tests.optim.helpers import DT
from tests.optim.problems import PROBLEMS

DOC = Path(__file__).resolve().parents[2] / "docs" / "reference" / "optimizers.md"


def _example() -> str:
    text = DOC.read_text(encoding="utf-8")
    match = re.search(r"<!-- dogleg-example -->\n```python\n(.*?)```", text, re.DOTALL)
    assert match, "docs/reference/optimizers.md lost its dogleg example"
    return match.group(1)


def _dogleg():
    namespace: dict = {}
    exec(compile(_example(), str(DOC), "exec"), namespace)  # noqa: S102 - the repository's own doc
    return namespace["Dogleg"]


def test_the_example_is_short_and_uses_public_names_only():
    code = _example()
    assert len(code.strip().splitlines()) < 30
    imported = re.findall(r"from difftune_torch\.optim import (.+)", code)
    names = [n.strip() for line in imported for n in line.split(",")]
    assert names and all(n in optim.__all__ for n in names)
    assert not re.search(r"\._(?!_)", code)  # no private attribute or module


@pytest.mark.parametrize("problem", PROBLEMS, ids=[p.name for p in PROBLEMS])
def test_the_documented_dogleg_solves_the_classic_problems(problem):
    Dogleg = _dogleg()
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    opt = Dogleg([x])
    for _ in range(400):
        opt.step(lambda: problem.residuals(x))
        if opt.last_step_info().status != "running":
            break
    f = float((problem.residuals(x.detach()) ** 2).sum())
    assert opt.last_step_info().status == "converged"
    assert f < 1e-14 if problem.f_star == 0 else f == pytest.approx(problem.f_star, rel=1e-5)


def test_the_documented_dogleg_works_batched_and_on_bounds():
    Dogleg = _dogleg()
    G = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=DT).expand(3, 2, 2)
    x = torch.nn.Parameter(torch.zeros(3, 2, dtype=DT))
    opt = Dogleg([{"params": [x], "lower": torch.tensor([0.0, -10.0], dtype=DT)}], radius=0.5)
    target = torch.tensor([[1.0, 1.0], [-1.0, 2.0], [0.5, -0.5]], dtype=DT)
    for _ in range(30):

        def model():
            e = x.detach() - target
            return optim.QuadraticModel(
                (e[:, None, :] @ G @ e[:, :, None]).reshape(3), 2.0 * (G @ e[:, :, None]).squeeze(-1), G
            )

        opt.step(model)
    solution = target.clone()
    solution[1, 0] = 0.0  # problem 1: the bound on the first component is active
    solution[1, 1] = target[1, 1] + 0.3 * target[1, 0] / 1.0  # minimiser over the free component
    torch.testing.assert_close(x.detach(), solution, rtol=1e-6, atol=1e-6)
    assert (x.detach()[:, 0] >= 0).all()
