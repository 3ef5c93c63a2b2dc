"""The command line's table of subcommands (cli/main.py COMMANDS) against what the modules add, and what a
`check` run imports: only its own module's tree, never numba, the twin or the front ends."""

import argparse
import subprocess
import sys
from pathlib import Path

from cdpr_printer.cli import main as cli_main

ROOT = Path(__file__).resolve().parent.parent


def test_the_command_table_names_every_subcommand_with_the_module_that_adds_it():
    found = {}
    for name in dict.fromkeys(cli_main.COMMANDS.values()):
        mod = __import__(f"cdpr_printer.{name}", fromlist=["add_parser"])
        sub = argparse.ArgumentParser().add_subparsers()
        (mod.add_parsers if hasattr(mod, "add_parsers") else mod.add_parser)(sub)
        found.update(dict.fromkeys(sub.choices, name))
    assert found == cli_main.COMMANDS
    # the full parser (help, docs/commands.md) has them all; one command's parser has that one
    full = cli_main.build_parser()
    assert set(full._subparsers._group_actions[0].choices) == set(cli_main.COMMANDS)
    one = cli_main.build_parser("check")
    assert set(one._subparsers._group_actions[0].choices) == {"check"}


def test_the_command_is_the_first_word_that_is_not_an_option():
    assert cli_main._command_of(["check", "part.gcode", "--config", "m.cfg"]) == "check"
    assert cli_main._command_of(["--version"]) is None
    assert cli_main._command_of([]) is None


def test_check_imports_neither_numba_nor_the_twin_nor_the_front_ends():
    script = (
        "import sys\n"
        "from cdpr_printer.cli.main import main\n"
        f"code = main(['check', {str(ROOT / 'gcode' / 'disc_short.gcode')!r}, '--config', "
        f"{str(ROOT / 'machine.cfg')!r}])\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] == 'numba' or m.startswith(('cdpr_printer.twin', "
        "'cdpr_printer.frontends', 'cdpr_printer.bus', 'cdpr_printer.sim', 'cdpr_printer.calibration')))\n"
        "print(code, bad)\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, cwd=ROOT)
    assert out.stdout.strip().splitlines()[-1] == "0 []"
