"""The `cdpr-printer` command line: one subcommand per job, each in the module that does it."""

from __future__ import annotations

import argparse
import sys

from cdpr_printer import __version__
from cdpr_printer.config.discovery import ENV_VAR, find_config
from cdpr_printer.errors import CdprError
from cdpr_printer.host.runlog import LOG, run_log_active, stop_run_log


def _subcommand_modules():
    """Modules that add subcommands, imported lazily so that one broken extra cannot stop the rest."""
    from cdpr_printer.cli import model

    mods = [model]
    for name in ("cli.init", "cli.plan", "cli.bus", "cli.calibrate", "cli.circle", "cli.simulate",
                 "cli.print", "cli.check", "frontends.console", "frontends.serial"):
        try:
            mods.append(__import__(f"cdpr_printer.{name}", fromlist=["add_parser"]))
        except ModuleNotFoundError as e:
            if e.name != f"cdpr_printer.{name}":
                raise
    return mods


CONFIG_HELP = (f"machine configuration (default: ${ENV_VAR}, ./machine.cfg, "
               "~/.config/cdpr-printer/machine.cfg, else the one shipped with cdpr-printer)")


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
            p.add_argument("--config", default=None, metavar="FILE", help=CONFIG_HELP)
        if "--platform" not in opts:
            p.add_argument("--platform", default=None, metavar="NAME",
                           help="platform from machine.cfg to use instead of its `platform:` choice")
    return parser


def _located(e: OSError) -> str:
    """An OSError as one line naming the path and what is wrong with it."""
    names = " -> ".join(str(n) for n in (e.filename, e.filename2) if n is not None)
    what = e.strerror or type(e).__name__
    return f"{names}: {what}" if names else str(e) or what


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if getattr(args, "needs_config", True):
            # every command finds its machine.cfg the same way (config/discovery.py); the choice goes to the log
            args.config_choice = find_config(getattr(args, "config", None))
            args.config = str(args.config_choice.path)
        return int(args.func(args) or 0)
    except CdprError as e:
        if run_log_active():
            LOG.error("%s", e)
        print(f"error: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # output piped into head and the like
        sys.stderr.close()
        return 0
    except OSError as e:  # a file or directory the command was given or writes: one line, not a traceback
        if run_log_active():
            LOG.error("%s", _located(e), exc_info=True)
        print(f"error: {_located(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        if run_log_active():
            LOG.warning("interrupted (Ctrl-C)")
        print("interrupted", file=sys.stderr)
        return 130
    except Exception:  # a bug: its traceback goes to the run log as well as to the terminal
        LOG.exception("internal error in %s", getattr(args, "command", "?"))
        raise
    finally:
        stop_run_log()


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
