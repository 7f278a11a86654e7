"""The ftc controller service: control, adaptation by policy reuse, the API and the command line."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ftc")
except PackageNotFoundError:  # pragma: no cover - running from a tree that was never installed
    __version__ = "0+unknown"
