"""The CLI's contract: commands exist, bad input is one line and exit status 2."""

from __future__ import annotations

import subprocess
import sys

from cli.main import run


def test_version_runs(capsys) -> None:
    assert run(["version"]) == 0
    assert "cmaskill" in capsys.readouterr().out


def test_unknown_command_is_usage_error() -> None:
    assert run(["no-such-command"]) == 2


def test_console_script_exit_status() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "cli.main", "no-such-command"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
