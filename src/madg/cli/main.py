"""Entry point of the ``madg`` command.

A command is a frozen settings dataclass (one docstring per field) and a function that
runs it. tyro turns the settings of every command into one command line with a
subcommand per command, so the CLI, config files and the Python API share one
definition. Command modules list theirs in a ``COMMANDS`` dict (name -> :class:`Command`)
and are named in :data:`MODULES`; a name may have two words (``madg bench solver``,
``madg plot dataset``), which become nested subcommands.

A command that reads a config file gives a ``defaults`` function: it builds the default
settings from the file (before the flags are parsed) and tyro parses the flags over
them, so a flag given on the command line always wins over the file, even where it
equals the built-in default.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Union


@dataclass(frozen=True)
class Command:
    """A CLI command: its settings dataclass and the function that runs it."""

    settings: type
    """Frozen dataclass of the command's settings (its fields become the flags)."""
    run: Callable[[Any], Any]
    """Runs the command on parsed settings; returns the exit status (None: 0)."""
    help: str = ""
    """One line for ``madg --help`` (default: the first line of ``run``'s docstring)."""
    defaults: Callable[[Sequence[str]], Any] | None = None
    """Optional: given the command's arguments, the settings to parse the flags over
    (required fields ``tyro.MISSING``); reads the config file the arguments name."""

    @property
    def summary(self) -> str:
        doc = (self.help or self.run.__doc__ or "").strip().splitlines()
        return doc[0] if doc else ""


#: Modules whose ``COMMANDS`` dicts (name -> Command) make up the command line.
MODULES = (
    "madg.cli.solver_commands",
    "madg.cli.data_commands",
    "madg.cli.learn_commands",
    "madg.cli.evaluate_commands",
    "madg.cli.infer_commands",
    "madg.cli.game_commands",
)


def commands() -> dict[str, Command]:
    """All registered commands, by name (``"bench solver"``, ``"generate"``, ...)."""
    out: dict[str, Command] = {}
    for mod in MODULES:
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name == mod:  # that stage has no commands yet
                continue
            raise
        out.update(getattr(m, "COMMANDS", {}))
    return out


def option_value(args: Sequence[str], name: str) -> str | None:
    """The value of ``--name VALUE`` or ``--name=VALUE`` in ``args`` (the last one
    given; None if absent), for ``defaults`` functions that read a file before the
    flags are parsed."""
    flags = {f"--{name}", f"--{name.replace('_', '-')}"}
    value = None
    for i, a in enumerate(args):
        key, eq, rest = a.partition("=")
        if key in flags:
            value = rest if eq else (args[i + 1] if i + 1 < len(args) else None)
    return value


def option_flag(args: Sequence[str], name: str) -> bool:
    """Whether the boolean flag ``--name`` is on in ``args`` (``--no-name`` turns it
    off; the last one wins)."""
    dashed = name.replace("_", "-")
    on = False
    for a in args:
        if a == f"--{dashed}":
            on = True
        elif a == f"--no-{dashed}":
            on = False
    return on


def config_defaults(settings: type, load: Callable[[Path], Mapping[str, Any]],
                    option: str = "config") -> Callable[[Sequence[str]], Any]:
    """A :attr:`Command.defaults` for settings with a ``--config FILE`` option: the
    file's values (``load(path)``: field name -> value) over the dataclass's defaults,
    required fields left to the command line. The command's ``run`` must then not
    apply the file again."""

    def defaults(args: Sequence[str]) -> Any:
        import tyro

        path = option_value(args, option)
        values: dict[str, Any] = {} if path is None else {**load(Path(path)), option: Path(path)}
        for f in dataclasses.fields(settings):
            if (f.name not in values and f.default is dataclasses.MISSING
                    and f.default_factory is dataclasses.MISSING):
                values[f.name] = tyro.MISSING
        return settings(**values)

    return defaults


def _annotated(name: str, cmd: Command, default: Any) -> Any:
    import tyro

    extra = {} if default is None else {"default": default}
    return Annotated[cmd.settings, tyro.conf.subcommand(
        name, description=cmd.help or cmd.run.__doc__ or "", **extra)]


def _cli_type(cmds: dict[str, Command], defaults: dict[str, Any]) -> Any:
    """The tyro type of the whole command line: a union with one subcommand per
    command, the two-word names grouped under their first word."""
    import tyro

    groups: dict[str, dict[str, Command]] = {}
    for name, cmd in cmds.items():
        head, _, tail = name.partition(" ")
        groups.setdefault(head, {})[tail] = cmd
    members = []
    for head, group in sorted(groups.items()):
        if "" in group:
            if len(group) > 1:
                raise ValueError(f"command {head!r} is also a group of commands")
            members.append(_annotated(head, group[""], defaults.get(head)))
            continue
        inner = [_annotated(tail, cmd, defaults.get(f"{head} {tail}"))
                 for tail, cmd in sorted(group.items())]
        if len(inner) == 1:  # a union needs two members: pad with a hidden None
            inner.append(Annotated[None, tyro.conf.Suppress])
        desc = "; ".join(f"{tail}: {cmd.summary.rstrip('.')}"
                         for tail, cmd in sorted(group.items()))
        members.append(Annotated[Union.__getitem__(tuple(inner)),
                                 tyro.conf.subcommand(head, description=desc)])
    if len(members) == 1:
        members.append(Annotated[None, tyro.conf.Suppress])
    return Union.__getitem__(tuple(members))


def _name_of(cmds: dict[str, Command], argv: Sequence[str]) -> str | None:
    if len(argv) >= 2 and f"{argv[0]} {argv[1]}" in cmds:
        return f"{argv[0]} {argv[1]}"
    return argv[0] if argv and argv[0] in cmds else None


def parse(argv: Sequence[str], cmds: dict[str, Command] | None = None) -> tuple[str, Any]:
    """The command ``argv`` names and its parsed settings (tyro exits on a bad flag or
    ``--help``); a command's ``defaults`` (its config file) are applied first."""
    import tyro

    cmds = commands() if cmds is None else cmds
    by_type = {cmd.settings: name for name, cmd in cmds.items()}
    if len(by_type) != len(cmds):
        raise ValueError("two commands share one settings class")
    defaults: dict[str, Any] = {}
    name = _name_of(cmds, argv)
    if name is not None:
        make = cmds[name].defaults
        if make is not None:
            defaults[name] = make(list(argv[len(name.split()):]))
    settings = tyro.cli(_cli_type(cmds, defaults), args=list(argv), prog="madg",
                        description="madg: maximum-entropy multi-agent dynamic games.")
    return by_type[type(settings)], settings


class Terminated(BaseException):
    """Raised in the main thread when the process receives SIGTERM, so that the same
    cleanup as for Ctrl-C (temporary files removed by their ``finally`` blocks) runs."""


def _on_sigterm(signum: int, frame: Any) -> None:
    raise Terminated


@contextlib.contextmanager
def _sigterm_raises() -> Any:
    """SIGTERM raises :class:`Terminated` while the block runs (main thread only; the
    previous handler is restored after)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def main(argv: list[str] | None = None) -> int:
    """Run ``madg``; returns the exit status (1 for an error, 128 + the signal's number
    when interrupted: 130 for Ctrl-C, 143 for SIGTERM)."""
    from madg.errors import MadgError

    argv = list(sys.argv[1:] if argv is None else argv)
    # Interruptions are clean from here on, also while the commands' modules (torch) load.
    name, prog = None, "madg"
    try:
        with _sigterm_raises():
            cmds = commands()
            if not argv:  # no command: the list of commands, and a failing status
                with contextlib.suppress(SystemExit):
                    parse(["--help"], cmds)
                return 2
            name = _name_of(cmds, argv)
            prog = f"madg{' ' + name if name else ''}"
            name, settings = parse(argv, cmds)
            result = cmds[name].run(settings)
    # madg's own errors, and files that are missing, present or locked: one line
    # (``madg NAME: error: ...``, exit status 1) instead of a traceback.
    except (MadgError, FileExistsError, FileNotFoundError, PermissionError,
            NotADirectoryError, IsADirectoryError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
    except MemoryError:
        print(f"{prog}: error: out of memory; use fewer episodes, a smaller batch or "
              "shards", file=sys.stderr)
        return 1
    # Interrupted: the ``finally`` blocks on the way up removed the temporary files.
    except KeyboardInterrupt:
        print(f"{prog}: interrupted (Ctrl-C); temporary files removed", file=sys.stderr)
        return 128 + signal.SIGINT
    except Terminated:
        print(f"{prog}: terminated (SIGTERM); temporary files removed", file=sys.stderr)
        return 128 + signal.SIGTERM
    except BrokenPipeError:
        # The reader of stdout went away (``madg ... | head``): stop quietly, as a
        # process killed by SIGPIPE would; later writes to stdout go nowhere.
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    return int(result) if isinstance(result, int) else 0


if __name__ == "__main__":
    raise SystemExit(main())
