"""The ``hwattack`` command line: one module per command, sharing :mod:`hwattack.cli.common`."""

from __future__ import annotations

import inspect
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

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        """A bad flag or value is one line too (``error: ... (see 'hwattack train --help')``, exit 2),
        not click's usage box: the box stays for ``--help`` and for a bare ``hwattack``."""
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode, **extra)
        # typer's click (vendored as typer._click) is reached through its public bases only
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except typer.Abort:
            console.print("aborted", highlight=False)
            sys.exit(1)
        except BrokenPipeError:  # `hwattack ... | head`: the reader has gone, nothing is left to say
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            sys.exit(1)
        except typer.TyperException as e:
            if type(e).__name__ == "NoArgsIsHelpError":  # `hwattack` alone: the help, as click shows it
                e.show()
                sys.exit(e.exit_code)
            ctx = getattr(e, "ctx", None)  # a usage error (a bad flag or value) knows its command
            hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
            print_error(f"{e.format_message()}{hint}")
            sys.exit(getattr(e, "exit_code", 2))
        sys.exit(code if isinstance(code, int) else 0)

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


def _reflow(doc: str) -> str:
    """A docstring's paragraphs each on one line: rich wraps them to the terminal, and a line break
    kept from the source would leave a word alone on a line."""
    return "\n\n".join(" ".join(p.split()) for p in inspect.cleandoc(doc).split("\n\n"))


for info in app.registered_commands:
    if info.help is None and info.callback is not None and info.callback.__doc__:
        info.help = _reflow(info.callback.__doc__)

__all__ = ["app", "common", "main"]


def main() -> None:  # pragma: no cover
    app()
