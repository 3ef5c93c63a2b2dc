"""Write docs/commands.md from the command line's own parsers (so it matches --help).

  python tools/gen_commands_doc.py        # rewrites docs/commands.md
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from cdpr_printer.cli.main import build_parser

ROOT = Path(__file__).resolve().parent.parent

INTRO = """# Command reference

`cdpr-printer COMMAND [options]`. Every command takes `--config FILE` (without it: `$CDPR_PRINTER_CONFIG`,
`./machine.cfg`, `~/.config/cdpr-printer/machine.cfg`, then the default shipped with cdpr-printer; see
[config.md](config.md#where-the-configuration-is-found)) and `--platform NAME` (a platform of machine.cfg
instead of its `platform:` choice). Lengths are in mm, angles in degrees and speeds in mm/s or mm/min at this
edge, as in G-code; everything inside is SI. Errors name the file, line and value and exit with status 1;
nothing moves on a rejected command.

G-code and host commands (what `print`, `console` and `serve` accept) are in [gcode.md](gcode.md) and
[console.md](console.md). This page is generated from the parsers by `tools/gen_commands_doc.py`.
"""


def render() -> str:
    os.environ["COLUMNS"] = "110"
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {a.dest: a.help for a in sub._choices_actions}
    out = [INTRO]
    for name, p in sub.choices.items():
        out.append(f"## `{name}`\n\n{helps.get(name, '')}\n\n```\n{p.format_help().rstrip()}\n```\n")
        for a in p._actions:  # sub-subcommands (calibrate …)
            if isinstance(a, argparse._SubParsersAction):
                inner = {c.dest: c.help for c in a._choices_actions}
                for sname, sp in a.choices.items():
                    out.append(f"### `{name} {sname}`\n\n{inner.get(sname, '') or ''}\n\n"
                               f"```\n{sp.format_help().rstrip()}\n```\n")
    return "\n".join(out)


if __name__ == "__main__":
    (ROOT / "docs" / "commands.md").write_text(render())
    print("wrote docs/commands.md")
