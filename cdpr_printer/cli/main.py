"""The `cdpr-printer` command line: one subcommand per job, each in the module that does it."""

from __future__ import annotations

import argparse
import sys

from cdpr_printer import __version__
from cdpr_printer.config.discovery import ENV_VAR, find_config
from cdpr_printer.errors import CdprError
from cdpr_printer.host.runlog import LOG, run_log_active, stop_run_log

# the module that adds each subcommand (tests/test_cli_commands.py holds this to what the modules add): a
# command line naming one imports that module alone, so `check` does not pay for the twin, the bus or the
# front ends at start-up
COMMANDS = {
    "config": "cli.model", "ik": "cli.model", "fk": "cli.model", "workspace": "cli.model", "init": "cli.init",
    "plan": "cli.plan", "bus-info": "cli.bus", "calibrate": "cli.calibrate", "circle-test": "cli.circle",
    "simulate": "cli.simulate", "sim-reset": "cli.simulate", "print": "cli.print", "check": "cli.check",
    "console": "frontends.console", "serve": "frontends.serial",
}


def _subcommand_modules(command: str | None = None):
    """Modules that add subcommands (only the one adding command, when it is given and known), imported lazily
    so that one broken extra cannot stop the rest."""
    names = [COMMANDS[command]] if command in COMMANDS else list(dict.fromkeys(COMMANDS.values()))
    mods = []
    for name in names:
        if name == "cli.model":  # the core commands: an import error there is not an absent extra
            from cdpr_printer.cli import model

            mods.append(model)
            continue
        try:
            mods.append(__import__(f"cdpr_printer.{name}", fromlist=["add_parser"]))
        except ModuleNotFoundError as e:
            if e.name != f"cdpr_printer.{name}":
                raise
    return mods


CONFIG_HELP = (f"machine configuration (default: ${ENV_VAR}, ./machine.cfg, "
               "~/.config/cdpr-printer/machine.cfg, else the one shipped with cdpr-printer)")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole command line, or with command (a known subcommand) only that subcommand's module's."""
    parser = argparse.ArgumentParser(
        prog="cdpr-printer",
        description="Host for an 8-cable, 6-DoF cable-driven parallel robot 3D printer. "
                    "Run a subcommand with --help for its options; docs/commands.md lists them all.")
    parser.add_argument("--version", action="version", version=f"cdpr-printer {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for mod in _subcommand_modules(command):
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


def _command_of(argv: list[str]) -> str | None:
    """The subcommand an argument list names: its first word that is not an option (the top level has only
    --version and --help, which take no value)."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command_of(argv))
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
