"""The extra is optional: difftune_torch imports without mujoco, difftune_torch.mujoco names the extra."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def run_without_mujoco(code: str) -> subprocess.CompletedProcess:
    blocked = "import sys; sys.modules['mujoco'] = None\n"  # `import mujoco` then raises ImportError
    return subprocess.run(
        [sys.executable, "-c", blocked + code],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )


def test_difftune_torch_imports_without_mujoco_and_the_subpackage_names_the_extra():
    done = run_without_mujoco(
        "import difftune_torch, difftune_torch.builder, difftune_torch.config\n"
        "try:\n    import difftune_torch.mujoco\nexcept ImportError as e:\n    print('ERROR:', e)\n"
    )
    assert done.returncode == 0, done.stderr
    assert 'ERROR: difftune_torch.mujoco needs MuJoCo: install the extra with pip install -e ".[mujoco]"' in done.stdout
