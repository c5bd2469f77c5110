"""The ``cgen-tool`` command line: one command per operator, made from its parameters.

Each field of an operator's parameters dataclass becomes an option (or, with
``argument=True``, a positional argument) with the field's default, help, choices and
bounds; booleans become ``--x/--no-x`` switches. The command builds the parameters and
runs the operator with a context whose progress bars are tqdm's, whose log prints, and
whose cancel token Ctrl-C and ``kill PID`` set. Nothing heavy is imported to build the
commands, so ``--help`` answers at once.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import sys
import types
import typing
from pathlib import Path
from typing import Any

import click

from cgen_tool import __version__
from cgen_tool.app.registry import Context, Operator, choices_of, registry
from cgen_tool.core.cancel import cancel_on_signals
from cgen_tool.core.errors import CgenError, error_line


def _base_type(hint: Any) -> type:
    """A field's type without ``| None`` and, for a tuple of values, its item type."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    if typing.get_origin(hint) is tuple:
        hint = typing.get_args(hint)[0]
    return hint


def _help(spec: dataclasses.Field) -> str:
    text = spec.metadata.get("help", "")
    return text() if callable(text) else text


def _click_type(spec: dataclasses.Field, base: type) -> Any:
    meta = spec.metadata
    known = choices_of(spec)
    if known is not None:
        return click.Choice(known)
    if base is Path:
        return click.Path(path_type=Path, file_okay=not meta.get("dir_only"))
    if base in (int, float) and (meta.get("minimum") is not None or meta.get("maximum") is not None):
        kind = click.IntRange if base is int else click.FloatRange
        return kind(meta.get("minimum"), meta.get("maximum"))
    return base


def _parameter(spec: dataclasses.Field, hint: Any) -> click.Parameter:
    meta = spec.metadata
    base = _base_type(hint)
    required = spec.default is dataclasses.MISSING and spec.default_factory is dataclasses.MISSING
    default = None if required else spec.default if spec.default is not dataclasses.MISSING else spec.default_factory()
    if meta.get("argument"):
        optional = {} if required else {"required": False, "default": default}
        return click.Argument([spec.name], type=_click_type(spec, base),
                              metavar=spec.name.upper() if required else f"[{spec.name.upper()}]", **optional)
    flags = list(meta.get("flags") or [f"--{spec.name.replace('_', '-')}"])
    if base is bool and not meta.get("is_flag"):
        long = next(f for f in flags if f.startswith("--"))
        flags = [f"{long}/--no-{long[2:]}"]
    options: dict[str, Any] = dict(help=_help(spec), show_default=not required and default not in (None, ()),
                                   required=required)
    if base is bool:
        options.update(is_flag=True, default=default)
    elif meta.get("flag_value") is not None:
        options.update(type=_click_type(spec, base), is_flag=False, flag_value=meta["flag_value"], default=None)
    else:
        options.update(type=_click_type(spec, base), default=default, multiple=meta.get("multiple", False))
    return click.Option([*flags, spec.name], **options)


def command(op: Operator) -> click.Command:
    """The click command of one operator."""
    def callback(**values: Any) -> None:
        params = op.params(**values)
        from tqdm import tqdm

        # Lines go through tqdm.write, which lifts a running bar out of their way.
        ctx = Context(progress=lambda **kw: tqdm(dynamic_ncols=True, file=sys.stderr, **kw),
                      log=lambda message: tqdm.write(message, file=sys.stdout),
                      warn=lambda message: tqdm.write(message, file=sys.stderr))
        # `kill PID` stops a background run as cleanly as Ctrl-C: work stopped, files whole.
        with cancel_on_signals(ctx.cancel, signal.SIGINT, signal.SIGTERM):
            status = getattr(op(params, ctx), "exit_status", 0)
        if status:
            sys.exit(status)

    help_text = op.help or (op.run.__doc__ or "")
    return OperatorCommand(op, callback=callback, help=help_text, short_help=help_text.split("\n\n")[0],
                           epilog=EXIT_STATUSES, context_settings={"help_option_names": ["-h", "--help"]})


class OperatorCommand(click.Command):
    """A command whose options are made from the operator's parameters when first needed:
    listing the commands reads no preset folder and no plugin."""

    def __init__(self, op: Operator, **kwargs: Any) -> None:
        super().__init__(op.name, **kwargs)
        self.operator = op
        self._made = False

    def get_params(self, ctx: click.Context) -> list[click.Parameter]:
        if not self._made:
            hints = typing.get_type_hints(self.operator.params)   # the annotations are strings
            self.params = [_parameter(spec, hints[spec.name]) for spec in dataclasses.fields(self.operator.params)]
            self._made = True
        return super().get_params(ctx)


class OperatorGroup(click.Group):
    """The commands, made from the registry when first asked for."""

    def _commands(self) -> dict[str, click.Command]:
        if not self.commands:
            for op in registry().values():
                self.add_command(command(op))
        return self.commands

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(self._commands())

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        return self._commands().get(name)


@click.group(cls=OperatorGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cgen-tool")
def cli() -> None:
    """Hand-object and hand-hand interactions on demand (ContactGen), with USD export
    and headless previews.

    Exit status: 0 all done; 1 an error; 2 a usage error; 3 some objects failed; 130
    interrupted."""


EXIT_STATUSES = """Exit status: 0 all done; 1 an error (one line on stderr: error: FILE: what is wrong);
2 a usage error (an unknown option or a bad value); 3 some objects failed (each recorded, the
others done); 130 interrupted (Ctrl-C or kill: finished work is kept, rerun to go on)."""


# numpy's floating-point complaints, attributed to whichever module did the arithmetic.
NUMPY_NOISE = r"(invalid value|divide by zero|overflow|underflow) encountered|Mean of empty slice|Degrees of freedom"


def _one_line_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                      file: Any = None, line: str | None = None) -> None:
    """Warnings as one line a user reads (``warning: ...``), without the source line Python adds."""
    text = " ".join(str(message).split())
    click.echo(f"warning: {text}", err=True)


def _usage_line(exc: click.UsageError) -> str:
    command = exc.ctx.command_path if exc.ctx is not None else "cgen-tool"
    return f"error: {' '.join(exc.format_message().split())} (see '{command} --help')"


def main() -> None:
    """Entry point: user errors become one line on stderr and a non-zero exit, never a traceback.

    Set CGEN_TOOL_DEBUG=1 to see the traceback of an unexpected error (a bug to report)."""
    import warnings
    # OpenMP threads that spin while they wait turn a busy laptop (a DCC app, a render, a second
    # job) into a crawl: 20 grasps took 131 s instead of 24 s on two shared cores. Sleeping
    # waits cost little when the cores are free. Set before torch starts its thread pool; the
    # command line's choice, not the library's (importing cgen_tool changes nothing).
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    # trimesh reports the fallbacks it recovers from as warnings with a traceback attached.
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    warnings.showwarning = _one_line_warning
    # numpy's "invalid value in divide" and the like are noise to a user: outputs are checked
    # for NaNs before they are written, and a NaN result is an error of its own.
    warnings.filterwarnings("ignore", category=RuntimeWarning, message=NUMPY_NOISE)
    debug = os.environ.get("CGEN_TOOL_DEBUG") not in (None, "", "0")
    try:
        cli.main(prog_name="cgen-tool", standalone_mode=False)
    except CgenError as exc:
        click.echo(error_line(exc), err=True)
        sys.exit(1)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.UsageError as exc:
        click.echo(_usage_line(exc), err=True)
        sys.exit(2)
    except click.ClickException as exc:
        click.echo(f"error: {' '.join(exc.format_message().split())}", err=True)
        sys.exit(exc.exit_code or 1)
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)
    except OSError as exc:   # disk full, read-only, a bad name: the file and the cause, not a traceback
        if debug:
            raise
        click.echo(error_line(exc), err=True)
        sys.exit(1)
    except Exception as exc:
        if debug:
            raise
        click.echo(error_line(exc), err=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
