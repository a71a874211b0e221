"""Every console script of pyproject.toml, and `python -m runtime`, starts and answers --help.

They run as subprocesses from the interpreter's own bin folder (.venv/bin under make test), so a
script that names a missing module, or a command that needs Blender just to print its usage,
fails here rather than on a user's machine."""
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def _help(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=600, cwd=REPO)


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_console_script_answers_help(name):
    script = BIN / name
    assert script.is_file(), f"{script} missing: reinstall the project (pip install --no-deps -e .)"
    r = _help(str(script))
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout


def test_python_m_runtime_is_the_runtime_script():
    r = _help(sys.executable, "-m", "runtime")
    assert r.returncode == 0, r.stderr
    assert r.stdout == _help(str(BIN / "runtime")).stdout


@pytest.mark.parametrize("command", ["dataset", "recording", "library"])
def test_scenegen_commands_answer_help_without_blender(command):
    r = _help(str(BIN / "scenegen"), command)
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout
    # Their modules load without bpy: only scenegen.blender imports it, and only to render.
    from scenegen.cli import COMMANDS

    probe = (f"import importlib, sys; importlib.import_module({COMMANDS[command][0]!r}); "
             "sys.exit(int('bpy' in sys.modules))")
    assert subprocess.run([sys.executable, "-c", probe], cwd=REPO, timeout=600).returncode == 0


def test_scenegen_lists_its_commands_and_refuses_none():
    r = _help(str(BIN / "scenegen"))
    assert all(name in r.stdout for name in ("dataset", "recording", "library"))
    r = subprocess.run([str(BIN / "scenegen")], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 2 and "COMMAND" in r.stderr
