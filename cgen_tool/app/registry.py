"""The operator registry: every user action, by name, with its parameters.

An :class:`Operator` is a name, a parameters dataclass (defaults, help and checks on its
fields: see :func:`param`) and ``run(params, ctx)``. The CLI (:mod:`cgen_tool.app.cli`)
makes one command per operator from its parameters, the Python API and the desktop app
call the same operators, and a studio adds its own through the ``cgen_tool.operators``
entry-point group (each entry point names an :class:`Operator`).

Operators' modules import only what describing them needs; the work's heavy imports
(torch, Open3D, pybullet) happen inside ``run``, so listing and ``--help`` stay fast.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any

from cgen_tool.core.cancel import CancelToken
from cgen_tool.core.errors import CgenError

OPERATOR_GROUP = "cgen_tool.operators"
# The built-in operators' modules, in the order `cgen-tool --help` lists them.
BUILTIN_MODULES = ("hand", "generate", "evaluate", "demo", "objects", "synth", "maps", "train",
                   "grab_import", "sequence", "interhand", "hand_on_hand", "edit", "desktop")


def param(default: Any = dataclasses.MISSING, help: str = "", *, flags: Sequence[str] = (),
          choices: Sequence[str] | Callable[[], Sequence[str]] | None = None, minimum: float | None = None,
          maximum: float | None = None, argument: bool = False, multiple: bool = False,
          flag_value: str | None = None, is_flag: bool = False, dir_only: bool = False) -> Any:
    """A parameter field: its default, its help, and what the CLI and :func:`check` need.

    ``flags`` are the option's names (default ``--field-name``), ``argument`` makes it
    positional, ``choices`` may be a function (preset folders are read when asked for),
    ``minimum``/``maximum`` bound numbers, ``multiple`` repeats an option into a tuple,
    ``flag_value`` is what a bare option means, ``is_flag`` a switch without ``--no-``.
    """
    meta = dict(help=help, flags=tuple(flags), choices=choices, minimum=minimum, maximum=maximum,
                argument=argument, multiple=multiple, flag_value=flag_value, is_flag=is_flag, dir_only=dir_only)
    if default is dataclasses.MISSING:
        return field(metadata=meta)
    return field(default=default, metadata=meta)   # immutable defaults only: tuples, not lists


# Seeds reach numpy, torch and Python's hash-free derivations; numpy's legacy generators take
# at most 32 bits, so that is every seed's range (a negative or a 70-bit seed was a traceback).
MAX_SEED = 2**32 - 1


def seed_param(help: str) -> Any:
    """A ``--seed`` field: 0 by default, 0 to :data:`MAX_SEED`."""
    return param(0, help, minimum=0, maximum=MAX_SEED)


@dataclass(kw_only=True)
class ExecutorParams:
    """Where the parallel work of ``batch``, ``synth`` and ``eval`` runs."""

    executor: str = param("local", "Run on this machine's processes (--workers of them) or on a Ray cluster "
                                   "(one worker per cluster CPU; pip install 'cgen-tool[ray]').",
                          choices=("local", "ray"))
    address: str | None = param(None, "With --executor ray: 'auto' (the cluster `ray start` began on this machine) "
                                      "or HOST:PORT of a head [default: a private Ray runtime of --workers CPUs].")

    def executor_choice(self) -> Any:
        from cgen_tool.core.executor import ExecutorChoice

        if self.address is not None and self.executor != "ray":
            raise CgenError("--address needs --executor ray")
        return ExecutorChoice(self.executor, self.address)


def choices_of(spec: dataclasses.Field) -> list[str] | None:
    choices = spec.metadata.get("choices")
    return list(choices() if callable(choices) else choices) if choices is not None else None


def check(params: Any) -> None:
    """Each field against its choices and bounds, a one-line :class:`CgenError` naming it
    otherwise; then the dataclass's own ``validate()``, if it has one."""
    for spec in dataclasses.fields(params):
        value = getattr(params, spec.name)
        name = f"--{spec.name.replace('_', '-')}"
        values = value if isinstance(value, tuple) else (value,)
        known = choices_of(spec)
        for item in values:
            if item is None:
                continue
            if known is not None and item not in known:
                raise CgenError(f"{name}: '{item}' is not one of {', '.join(known)}")
            low, high = spec.metadata.get("minimum"), spec.metadata.get("maximum")
            if isinstance(item, (int, float)) and not isinstance(item, bool):
                if item != item or (low is not None and item < low) or (high is not None and item > high):
                    bounds = f"at least {low}" if high is None else f"between {low} and {high}"
                    raise CgenError(f"{name}: {item} must be {bounds}")
    validate = getattr(params, "validate", None)
    if validate is not None:
        validate()


class Progress:
    """What ``ctx.progress(...)`` returns when nobody watches: a bar that shows nothing."""

    def __init__(self, total: int | None = None, **_: Any) -> None:
        self.total, self.n = total, 0

    def update(self, n: int = 1) -> None:
        self.n += n

    def set_postfix_str(self, text: str) -> None:
        pass

    def close(self) -> None:
        pass


@dataclass
class Context:
    """What an operator gets besides its parameters, from whichever front end runs it.

    ``progress(total=, desc=, unit=, initial=)`` makes a bar (tqdm's interface: ``update``,
    ``set_postfix_str``, ``close``); ``cancel`` is set from any thread to stop the work
    between objects; ``log`` takes the lines a user reads (the CLI prints them)."""

    progress: Callable[..., Any] = Progress
    cancel: CancelToken = field(default_factory=CancelToken)
    log: Callable[[str], None] = field(default=logging.getLogger("cgen_tool").info)
    warn: Callable[[str], None] = field(default=logging.getLogger("cgen_tool").warning)


@dataclass(frozen=True)
class Operator:
    """One user action. ``run(params, ctx)`` returns the action's result; a result with an
    ``exit_status`` attribute tells the CLI how to exit (0: all done)."""

    name: str
    params: type
    run: Callable[[Any, Context], Any]
    help: str = ""

    def __call__(self, params: Any = None, ctx: Context | None = None, **values: Any) -> Any:
        """Run with ``params`` (or the parameters dataclass made from ``values``)."""
        params = params if params is not None else self.params(**values)
        check(params)
        return self.run(params, ctx or Context())


def operator(name: str, params: type, help: str = "") -> Callable[[Callable], Operator]:
    """Decorator: ``@operator("generate", GenerateParams)`` over ``def run(params, ctx)``."""
    def wrap(run: Callable[[Any, Context], Any]) -> Operator:
        return Operator(name, params, run, help or (run.__doc__ or "").strip())
    return wrap


def registry() -> dict[str, Operator]:
    """Every operator by name: the built-in ones, then those plugins install."""
    from importlib import import_module

    found: dict[str, Operator] = {}
    for module in BUILTIN_MODULES:
        for value in vars(import_module(f"cgen_tool.app.operators.{module}")).values():
            if isinstance(value, Operator):
                found[value.name] = value
    for entry in entry_points(group=OPERATOR_GROUP):
        try:
            value = entry.load()
        except Exception as exc:  # a broken plugin must not take the tool down with it
            logging.getLogger("cgen_tool").warning("plugin operator %s cannot load: %s", entry.name, exc)
            continue
        if not isinstance(value, Operator):
            raise CgenError(f"entry point {entry.name} ({entry.value}) in {OPERATOR_GROUP} is not an Operator")
        found.setdefault(value.name, value)
    return found

