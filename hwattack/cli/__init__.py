"""The ``hwattack`` command line: one module per command, sharing :mod:`hwattack.cli.common`."""

from __future__ import annotations

import os
import sys

import typer
import typer.core
import typer.exceptions

from hwattack.cli import common, compare, evaluate, record, reproduce, scenarios, train, tune
from hwattack.cli.common import console, fail, os_error, out, print_error
from hwattack.compute import use_one_thread
from hwattack.config import ConfigError, one_line
from hwattack.interrupt import exit_code, signals_raise


class _Boundary(typer.core.TyperGroup):
    """The one place where whatever a command raises becomes one line on stderr and an exit code:
    2 for bad input (ConfigError, a path that cannot be written), 1 for a full disk or a failure of
    the program itself (HWATTACK_TRACEBACK=1 shows its traceback), 130 / 143 for SIGINT / SIGTERM.
    The signals raise inside the command (interrupt.signals_raise), so its ``finally`` blocks end
    child processes and remove temp files first."""

    def invoke(self, ctx):
        with signals_raise():
            try:
                return super().invoke(ctx)
            except (typer.Exit, typer.Abort, typer.exceptions.TyperException):  # usage errors: typer prints them
                raise
            except Exception:
                if os.environ.get("HWATTACK_TRACEBACK"):  # for a bug report: the whole traceback
                    raise
                self._one_line(sys.exc_info()[1])
            except KeyboardInterrupt as e:  # interrupt.Signalled included
                name = getattr(e, "signal_name", "SIGINT")
                console.print(f"[bold yellow]{name}[/]: stopped", highlight=False)
                raise typer.Exit(code=exit_code(e)) from None

    @staticmethod
    def _one_line(e: Exception) -> None:
        if isinstance(e, ConfigError):
            fail(str(e))
        if isinstance(e, OSError):
            os_error(e)
        print_error(f"unexpected {type(e).__name__}: {one_line(e, 300)} (HWATTACK_TRACEBACK=1 shows where)")
        raise typer.Exit(code=1) from None


def _flags_without_type(option_class=getattr(typer.core, "TyperOption", None)) -> None:
    """typer's rich help prints a type for every option, ``<bool>`` even for a flag that takes no
    value; a flag shows none, as in click's own help. (No setting of typer turns it off.)"""
    show = getattr(option_class, "display_type_rich", None)
    if show is None:
        return

    def display_type_rich(self, ctx):
        return None if getattr(self, "is_flag", False) and self.metavar is None else show(self, ctx)

    option_class.display_type_rich = display_type_rich


_flags_without_type()
app = typer.Typer(cls=_Boundary, add_completion=False, no_args_is_help=True,
                  help="Attacks on AV car following, and defenders that stay safe.")

def _print_version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        out.print(f"hwattack {version('hwattack')}", highlight=False)
        raise typer.Exit()


@app.callback()
def _single_torch_thread(
    _version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                  help="Print the version and exit."),
) -> None:
    """Every command runs torch on one thread: on these 2-core machines a second thread makes
    small-batch inference and SB3 training several times slower."""
    use_one_thread()


for command in (train, evaluate, record, compare, reproduce, tune, scenarios):
    command.register(app)

__all__ = ["app", "common", "main"]


def main() -> None:  # pragma: no cover
    app()
