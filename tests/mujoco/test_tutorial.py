"""docs/tutorials/mujoco.md: the user file runs as written, on a model the packaged presets do not ship."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PAGE = ROOT / "docs" / "tutorials" / "mujoco.md"


def user_file() -> str:
    (snippet,) = re.findall(r"^```python\n(.*?)^```", PAGE.read_text(), flags=re.M | re.S)
    return snippet


def test_the_user_file_has_at_most_25_lines():
    assert len(user_file().splitlines()) <= 25


@pytest.mark.slow
def test_the_user_file_tunes_a_users_arm(tmp_path):
    shutil.copy(ROOT / "tests" / "mujoco" / "data" / "user_arm.xml", tmp_path / "robot.xml")
    (tmp_path / "tune.py").write_text(user_file())
    done = subprocess.run(
        [sys.executable, "tune.py"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"},
    )
    assert done.returncode == 0, done.stderr[-3000:]
    first, last = map(float, re.search(r"RMSE ([0-9.]+) -> ([0-9.]+) rad", done.stdout).groups())
    assert last <= 0.5 * first  # the ALM preset keeps a delay margin of one sample: 0.255 -> 0.0865 rad
    assert "k_p[0]" in done.stdout
