"""The Typer app of the ``ddscbf-gp`` command line, its console and what every command shares: one-line
errors, Ctrl-C handling, warnings printed once, output paths checked before any work."""

from __future__ import annotations

import contextlib
import functools
import warnings

import typer
from rich.console import Console
from rich.markup import escape

warnings.filterwarnings("ignore", message=".*torch.jit.script.*is deprecated", category=DeprecationWarning)


class _App(typer.Typer):
    """The Typer app, whose usage errors (wrong types, out-of-range numbers, unknown options) print one line."""

    def __call__(self, *args, **kwargs):
        import sys

        try:  # typer >= 0.2x vendors click: its exceptions, not those of a separately installed click
            from typer import _click as click
        except ImportError:
            import click

        aborts = tuple(
            t for t in (getattr(click.exceptions, "Abort", None), getattr(typer, "Abort", None)) if t
        )
        if kwargs.get("standalone_mode", True) is not True:
            return super().__call__(*args, **kwargs)
        try:
            rv = super().__call__(*args, **{**kwargs, "standalone_mode": False})
        except click.exceptions.ClickException as exc:
            if type(exc).__name__ == "NoArgsIsHelpError":  # `ddscbf-gp` / `ddscbf-gp CMD` alone: the help
                exc.show()
                sys.exit(exc.exit_code)
            ctx = getattr(exc, "ctx", None)
            where = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
            console.print(
                f"[bold red]error:[/] {escape(' '.join(exc.format_message().split()))}{where}", soft_wrap=True
            )
            sys.exit(exc.exit_code)
        except aborts:
            console.print("[bold red]error:[/] aborted", soft_wrap=True)
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


app = _App(
    add_completion=False, no_args_is_help=True, help="Data-driven stochastic CBFs with GP-learned diffusion."
)
console = Console(width=None if __import__("sys").stdout.isatty() else 150)


def fail(exc: Exception) -> None:
    console.print(f"[bold red]error:[/] {escape(' '.join(str(exc).split()))}", soft_wrap=True)
    raise typer.Exit(code=2)


def interruptible(fn):
    """Ctrl-C (SIGINT) during a command: one line on the console and exit code 130, no traceback. Outputs are
    written atomically (temp file + rename), so an interrupted command leaves existing files as they were."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:
            console.print(
                f"[bold red]error:[/] interrupted (Ctrl-C) during `{fn.__name__}`; nothing was written "
                "(files it was writing were discarded, existing files are unchanged)",
                soft_wrap=True,
            )
            raise typer.Exit(code=130) from None

    return wrapper


@contextlib.contextmanager
def warnings_to_console():
    """Collect the library's warnings during a command and print each distinct one once, in one line."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        try:
            yield
        finally:
            seen = set()
            for w in caught:
                msg = " ".join(str(w.message).split())
                if msg in seen:
                    continue
                seen.add(msg)
                console.print(f"[bold yellow]warning:[/] {escape(msg)}", soft_wrap=True)


def check_outputs(**paths) -> None:
    """Check every output path (``--out``, ``--json``, ``--record``) before any work; one-line error naming the option."""
    from ..provenance import check_writable

    for option, path in paths.items():
        if path is not None:
            check_writable(path, "--" + option.replace("_", "-"))
