"""Which machine.cfg a command uses, found from anywhere, and `init`'s copy of the shipped one to edit.

    find_config(explicit=None, environ=os.environ, cwd=None) -> ConfigChoice(path, origin)
        the first of: --config FILE; $CDPR_PRINTER_CONFIG; ./machine.cfg; the user's configuration
        directory ($XDG_CONFIG_HOME/cdpr-printer/machine.cfg, ~/.config/… without it); the default shipped
        inside the package (cdpr_printer/data/machine.cfg, the repository's machine.cfg itself)
    ConfigChoice.describe() -> "PATH (from …)"      what `config` and the run log say
    user_config_dir(environ) -> Path ; shipped_default() -> Path ; is_shipped_default(path) -> bool
    init_config(directory=None, force=False) -> Path   writes DIRECTORY/machine.cfg (default: the user's
        configuration directory), a copy of the shipped default; ConfigError if one is there without force
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from cdpr_printer.errors import ConfigError

ENV_VAR = "CDPR_PRINTER_CONFIG"
FILE_NAME = "machine.cfg"
APP_DIR = "cdpr-printer"

# ConfigChoice.origin values, in the order find_config tries them
FROM_OPTION = "--config"
FROM_ENV = f"${ENV_VAR}"
FROM_CWD = "the working directory"
FROM_USER = "the user's configuration directory"
FROM_PACKAGE = "the default shipped with cdpr-printer"


@dataclass(frozen=True)
class ConfigChoice:
    path: Path
    origin: str  # one of the FROM_* values

    def describe(self) -> str:
        hint = "; `cdpr-printer init` writes a copy to edit" if self.origin == FROM_PACKAGE else ""
        return f"{self.path} (from {self.origin}{hint})"


def user_config_dir(environ=None) -> Path:
    env = os.environ if environ is None else environ
    base = env.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return Path(base) / APP_DIR


def shipped_default() -> Path:
    """The machine.cfg inside the installed package."""
    return Path(str(resources.files("cdpr_printer") / "data" / FILE_NAME))


def is_shipped_default(path: str | Path) -> bool:
    """Whether `path` is the package's own file (its directory resolved, not the file: in a source tree the
    package file is a link to the repository's machine.cfg, which stays the user's to edit)."""
    def where(p: Path) -> Path:
        p = Path(p).absolute()
        return p.parent.resolve() / p.name

    return where(Path(path)) == where(shipped_default())


def find_config(explicit: str | Path | None = None, environ=None, cwd: str | Path | None = None) -> ConfigChoice:
    """The configuration a command uses; see the module docstring. An explicit file or $CDPR_PRINTER_CONFIG is
    taken as given (a missing one is an error, never a fall-through to another machine's file)."""
    env = os.environ if environ is None else environ
    if explicit is not None and str(explicit) != "":
        return ConfigChoice(Path(explicit), FROM_OPTION)
    named = env.get(ENV_VAR)
    if named:
        path = Path(named).expanduser()
        if not path.is_file():
            what = "is a directory" if path.is_dir() else "no such file"
            raise ConfigError(f"{path}: {what} (named by ${ENV_VAR}); unset it or point it at a machine.cfg")
        return ConfigChoice(path, FROM_ENV)
    here = Path(cwd) if cwd is not None else Path.cwd()
    local = here / FILE_NAME
    if local.is_file():
        return ConfigChoice(Path(FILE_NAME) if cwd is None else local, FROM_CWD)
    user = user_config_dir(env) / FILE_NAME
    if user.is_file():
        return ConfigChoice(user, FROM_USER)
    return ConfigChoice(shipped_default(), FROM_PACKAGE)


def init_config(directory: str | Path | None = None, force: bool = False, environ=None) -> Path:
    """Write a copy of the shipped machine.cfg to edit (atomically); the path written."""
    target_dir = Path(directory) if directory is not None else user_config_dir(environ)
    target = target_dir / FILE_NAME
    if target_dir.exists() and not target_dir.is_dir():
        raise ConfigError(f"{target_dir}: is not a directory")
    if target.exists() and not force:
        raise ConfigError(f"{target}: already exists; edit it, or `cdpr-printer init --force` to overwrite it "
                          "with the shipped default")
    try:
        text = shipped_default().read_bytes()
    except OSError as e:
        raise ConfigError(f"{shipped_default()}: cannot read the shipped machine.cfg: {e.strerror}") from None
    try:
        target_dir.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{FILE_NAME}.", dir=target_dir)
    except OSError as e:
        raise ConfigError(f"{target_dir}: cannot write the configuration there: {e.strerror}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target
