"""The ``mrhil`` command line: one dispatcher, subcommands as plugins.

Subcommands are discovered from the ``mrhil.commands`` entry-point group (see
``pyproject.toml``). Each names a module exposing ``add_subparser(subparsers)``,
which registers an ``argparse`` sub-parser whose ``func(args) -> int`` runs it.
A command whose module fails to import is listed as unavailable; the others work.

Exit codes: 0 success, 1 runtime failure, 2 usage error (argparse's convention). Errors of the
project's own exception trees are printed as one line (``--debug`` shows the traceback); an error
with an ``exit_code`` attribute (e.g. ``bridge.errors.BusSpecError``) exits with that code.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence
from importlib.metadata import entry_points

from bridge._version import __version__

GROUP = "mrhil.commands"
OWN_PACKAGES = ("bridge", "controller", "plant_sim")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every ``--help`` shows defaults: ``(default: X)`` after each option that takes a value and has one.

    Keeps the description's own line breaks (module docstrings); leaves out flags (``store_true``...),
    ``None`` defaults and help strings that already say what the default is.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if text is argparse.SUPPRESS or "default" in text.lower() or not action.option_strings:
            return action.help
        describe = getattr(action, "default_text", None)
        if callable(describe):  # a default that lives elsewhere (the model's, the config's): asked for now
            shown = str(describe()).replace("%", "%%")
            return f"{text} (default: {shown})" if text else f"(default: {shown})"
        if action.default is None or action.default is argparse.SUPPRESS or action.nargs == 0:
            return action.help
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


def show_default(action: argparse.Action, describe: Callable[[], object]) -> argparse.Action:
    """Show ``describe()`` as ``action``'s default in ``--help``: for an option whose argparse default
    is None because its real default lives elsewhere (a dataclass field, a config file). ``describe`` is
    called only when the help is printed, so heavy imports stay out of ``mrhil``'s start-up."""
    setattr(action, "default_text", describe)  # noqa: B010 - argparse.Action has no slot for it
    return action


def use_help_formatter(parser: argparse.ArgumentParser) -> None:
    """Give ``parser`` and every sub-parser below it :class:`HelpFormatter` (a plugin that set a plain
    or raw-description formatter gets the defaults shown as well)."""
    plain = (argparse.HelpFormatter, argparse.RawDescriptionHelpFormatter)
    if parser.formatter_class in plain:
        parser.formatter_class = HelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                use_help_formatter(child)


class CommandError(Exception):
    """A subcommand failed in a way the user can act on; the message names the cause."""


class UsageError(CommandError):
    """A subcommand got a bad value that argparse could not check; exits 2."""


def _command_modules() -> list[tuple[str, str]]:
    return sorted((ep.name, ep.value) for ep in entry_points(group=GROUP))


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, str]]:
    """Build the top-level parser; returns it and ``{command: import error}`` for broken commands."""
    parser = argparse.ArgumentParser(
        prog="mrhil",
        description="HIL semi-active MR damper control over CAN with a fractional-order plant.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"mrhil {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    broken: dict[str, str] = {}
    for name, module_name in _command_modules():
        try:
            module = importlib.import_module(module_name)
            module.add_subparser(sub)
        except Exception as err:  # one broken plugin must not take the CLI down
            broken[name] = f"{type(err).__name__}: {err}"
            stub = sub.add_parser(name, help=f"(unavailable: {broken[name]})")
            stub.set_defaults(func=None, _broken=broken[name])
    use_help_formatter(parser)
    return parser, broken


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mrhil`` console script."""
    parser, _ = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    func = getattr(args, "func", None)
    if func is None:
        print(f"mrhil {args.command}: unavailable: {getattr(args, '_broken', 'no handler')}", file=sys.stderr)
        return 1
    try:
        return int(func(args) or 0)
    except UsageError as err:
        if args.debug:
            raise
        print(f"mrhil {args.command}: error: {err}", file=sys.stderr)
        return 2
    except CommandError as err:
        if args.debug:
            raise
        print(f"mrhil {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"mrhil {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        if args.debug:
            raise
        if type(err).__module__.split(".")[0] in OWN_PACKAGES:
            # the packages' own error trees name the offending value; exit_code 2 marks usage errors
            print(f"mrhil {args.command}: error: {err}", file=sys.stderr)
            return int(getattr(err, "exit_code", 1))
        print(f"mrhil {args.command}: internal error: {type(err).__name__}: {err} "
              "(rerun with --debug for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
