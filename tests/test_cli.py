"""The ``ftc`` entry point itself (each command group is tested beside its package)."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import version


def test_version_prints_the_installed_package_version() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "service.cli", "--version"],
        capture_output=True, text=True, timeout=120, check=False,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"ftc {version('ftc')}"


def test_a_bad_setting_is_one_line_naming_the_variable() -> None:
    import os

    done = subprocess.run(
        [sys.executable, "-m", "service.cli", "--version"],
        capture_output=True, text=True, timeout=120, check=False, env={**os.environ, "FTC_LOG_FORMAT": "xml"},
    )
    assert done.returncode == 2
    expected = "ftc: invalid FTC_LOG_FORMAT: Input should be 'text' or 'json'"
    assert done.stderr.strip().splitlines() == [expected]
