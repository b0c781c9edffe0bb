"""Run the CLI in-process (CliRunner) and as a real subprocess."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

from typer.testing import CliRunner

from ovla_data.cli.app import app


def invoke(*args: str):
    return CliRunner().invoke(app, list(args))


def run_cli(*args: str, check: bool = False, **kwargs) -> subprocess.CompletedProcess:
    """``ovla-data ARGS`` as a subprocess (the installed console script when on PATH)."""
    exe = shutil.which("ovla-data", path=os.path.dirname(sys.executable))
    cmd = [exe] if exe else [sys.executable, "-c", "from ovla_data.cli.app import main; main()"]
    return subprocess.run(cmd + list(args), capture_output=True, text=True, check=check,
                          timeout=120, **kwargs)
