"""The ``ddscbf-gp`` command line (typer + rich): one thin module per group of commands, registered on one app.

:mod:`.app` (the app, its console and what every command shares), :mod:`.system_commands` (``systems``,
``simulate``, ``collect``, ``inspect``), :mod:`.fit_command` (``fit``), :mod:`.run_commands` (``run``,
``verify``, ``sweep``) and :mod:`.log_commands` (the trajectory-log paths of ``collect`` and ``fit``)."""

from __future__ import annotations

from . import fit_command, run_commands, system_commands  # noqa: F401  (registers the commands)
from .app import app, console
from .run_commands import print_run_table
from .system_commands import resolve_system

__all__ = ["app", "console", "main", "print_run_table", "resolve_system"]


def main() -> None:  # pragma: no cover
    app()
