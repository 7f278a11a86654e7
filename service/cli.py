"""The ``ftc`` command line: one typer app, each command group in its own module under service/commands.

Groups are imported when the app is built so that a broken optional part (say, Ray) only affects its
own command.
"""

from __future__ import annotations

import importlib
import logging
from typing import Annotated

import typer
from pydantic import ValidationError

from service import __version__
from service.logs import configure_logging
from service.settings import get_settings

app = typer.Typer(no_args_is_help=True, add_completion=False, help="Fault-tolerant fuel-system control.")


def _show_version(value: bool) -> None:
    if value:
        typer.echo(f"ftc {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_show_version, is_eager=True, help="Print the version and exit."),
    ] = False,
) -> None:
    """Fault-tolerant fuel-system control."""

# (module under service.commands, attribute, group name or None for top-level commands)
_GROUPS: list[tuple[str, str, str | None]] = [
    ("simulate", "register", None),
    ("identify", "register", None),
    ("db", "app", "db"),
    ("library", "app", "library"),
    ("train", "register", None),
    ("serve", "register", None),
    ("demo", "register", None),
    ("experiment", "app", "experiment"),
]


def _build() -> None:
    for module_name, attr, group in _GROUPS:
        try:
            module = importlib.import_module(f"service.commands.{module_name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"service.commands.{module_name}":
                continue  # that command group is not written yet
            raise
        target = getattr(module, attr)
        if group is None:
            target(app)
        else:
            app.add_typer(target, name=group)


def main() -> None:
    """Entry point of the console script."""
    try:
        settings = get_settings()
    except ValidationError as exc:  # a bad FTC_* variable: say which, in one line each, and stop
        for error in exc.errors():
            name = "FTC_" + "_".join(str(part) for part in error["loc"]).upper()
            typer.echo(f"ftc: invalid {name}: {error['msg']}", err=True)
        raise SystemExit(2) from None
    configure_logging(logging.WARNING, settings.log_format)
    _build()
    app()


if __name__ == "__main__":
    main()
