"""`cdpr-printer init [DIR]`: a copy of the shipped machine.cfg to edit (config/discovery.py)."""

from __future__ import annotations

from cdpr_printer.config.discovery import ENV_VAR, FILE_NAME, init_config


def add_parser(sub) -> None:
    p = sub.add_parser("init", help="write a copy of the default machine.cfg to edit",
                       description="Write DIR/machine.cfg, a copy of the configuration shipped with cdpr-printer "
                                   "(default DIR: $XDG_CONFIG_HOME/cdpr-printer, ~/.config/cdpr-printer without "
                                   "it, where every command finds it). Commands look for the configuration in: "
                                   f"--config, ${ENV_VAR}, ./{FILE_NAME}, that directory, then the shipped "
                                   "default. An existing file is kept unless --force.")
    p.add_argument("dir", nargs="?", default=None, metavar="DIR",
                   help="directory to write machine.cfg into (default: the user's configuration directory)")
    p.add_argument("--force", action="store_true", help="overwrite an existing machine.cfg there")
    p.set_defaults(func=run, needs_config=False)


def run(args) -> int:
    path = init_config(args.dir, force=args.force)
    print(f"wrote {path}: edit it (every option: docs/config.md)")
    if args.dir is not None:
        print(f"it is used when you run from {path.parent}, with --config {path} or with {ENV_VAR}={path}")
    return 0
