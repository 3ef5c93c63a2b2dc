"""The `cdpr-printer` command line: one subcommand per job, each in the module that does it."""

from __future__ import annotations

import argparse
import sys

from cdpr_printer import __version__
from cdpr_printer.errors import CdprError


def _subcommand_modules():
    """Modules that add subcommands, imported lazily so that one broken extra cannot stop the rest."""
    from cdpr_printer.cli import model

    mods = [model]
    for name in ("cli.plan", "cli.bus", "cli.calibrate", "cli.circle", "cli.simulate",
                 "cli.print", "cli.check", "frontends.console", "frontends.serial"):
        try:
            mods.append(__import__(f"cdpr_printer.{name}", fromlist=["add_parser"]))
        except ModuleNotFoundError as e:
            if e.name != f"cdpr_printer.{name}":
                raise
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cdpr-printer",
        description="Host for an 8-cable, 6-DoF cable-driven parallel robot 3D printer. "
                    "Run a subcommand with --help for its options; docs/commands.md lists them all.")
    parser.add_argument("--version", action="version", version=f"cdpr-printer {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for mod in _subcommand_modules():
        if hasattr(mod, "add_parsers"):
            mod.add_parsers(sub)
        else:
            mod.add_parser(sub)
    for p in sub.choices.values():
        opts = {o for a in p._actions for o in a.option_strings}
        if "--config" not in opts:
            p.add_argument("--config", default="machine.cfg", metavar="FILE",
                           help="machine configuration (default: machine.cfg)")
        if "--platform" not in opts:
            p.add_argument("--platform", default=None, metavar="NAME",
                           help="platform from machine.cfg to use instead of its `platform:` choice")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CdprError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # output piped into head and the like
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
