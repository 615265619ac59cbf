"""Entry point of the ``madg`` command.

A command is a frozen settings dataclass (one docstring per field) and a function that
runs it; tyro turns the dataclass into a typed command line, so the CLI, config files
and the Python API share one definition. Command modules list theirs in a ``COMMANDS``
dict and are named in :data:`MODULES`; a name may have two words (``madg bench
solver``, ``madg plot dataset``).
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Command:
    """A CLI command: its settings dataclass and the function that runs it."""

    settings: type
    run: Callable[[Any], Any]
    help: str = ""


#: Modules whose ``COMMANDS`` dicts (name -> function) make up the command line.
MODULES = (
    "madg.cli.solver_commands",
    "madg.cli.data_commands",
    "madg.cli.learn_commands",
    "madg.cli.evaluate_commands",
    "madg.cli.infer_commands",  # [inverse] madg infer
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


def _usage(cmds: dict[str, Command]) -> str:
    lines = [
        "usage: madg COMMAND [ARGS...]   (madg COMMAND --help for its options)",
        "",
        "commands:",
    ]
    width = max(len(k) for k in cmds) if cmds else 0
    for name, cmd in sorted(cmds.items()):
        doc = (cmd.help or cmd.run.__doc__ or "").strip().splitlines()
        lines.append(f"  {name.ljust(width)}  {doc[0] if doc else ''}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run ``madg``; returns the exit status."""
    import tyro

    from madg.errors import MadgError

    argv = list(sys.argv[1:] if argv is None else argv)
    cmds = commands()
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(cmds))
        return 0 if argv else 2
    name = None
    if len(argv) >= 2 and f"{argv[0]} {argv[1]}" in cmds:
        name, rest = f"{argv[0]} {argv[1]}", argv[2:]
    elif argv[0] in cmds:
        name, rest = argv[0], argv[1:]
    if name is None:
        print(f"madg: unknown command {' '.join(argv[:2])!r}\n\n{_usage(cmds)}", file=sys.stderr)
        return 2
    cmd = cmds[name]
    settings: Any = tyro.cli(
        cmd.settings, args=rest, prog=f"madg {name}", description=cmd.help or cmd.run.__doc__
    )
    try:
        result = cmd.run(settings)
    except (MadgError, FileExistsError, FileNotFoundError, PermissionError) as e:
        print(f"madg {name}: error: {e}", file=sys.stderr)
        return 1
    return int(result) if isinstance(result, int) else 0


if __name__ == "__main__":
    raise SystemExit(main())
