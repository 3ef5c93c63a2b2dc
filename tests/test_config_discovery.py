"""machine.cfg found from anywhere (--config, $CDPR_PRINTER_CONFIG, ./machine.cfg, the user's configuration
directory, the shipped default), `init`, and the one source of truth between the repository and the package."""

import fnmatch
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from cdpr_printer.cli.main import main
from cdpr_printer.config.discovery import (
    ENV_VAR,
    FROM_CWD,
    FROM_ENV,
    FROM_OPTION,
    FROM_PACKAGE,
    FROM_USER,
    find_config,
    init_config,
    is_shipped_default,
    shipped_default,
)
from cdpr_printer.config.loader import load_machine
from cdpr_printer.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def places(tmp_path, monkeypatch):
    """An empty working directory and user configuration directory, no $CDPR_PRINTER_CONFIG."""
    work = tmp_path / "work"
    work.mkdir()
    xdg = tmp_path / "xdg"
    monkeypatch.chdir(work)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(xdg))
    monkeypatch.delenv(ENV_VAR, raising=False)
    return work, xdg / "cdpr-printer"


def _cfg(path: Path, tool_offset_mm: int) -> Path:
    """A valid machine.cfg told apart by its tool offset."""
    path.parent.mkdir(parents=True, exist_ok=True)
    text = (ROOT / "machine.cfg").read_text()
    assert text.count("tool_offset: [0, 0, -200]") == 2
    path.write_text(text.replace("tool_offset: [0, 0, -200]", f"tool_offset: [0, 0, {tool_offset_mm}]"))
    return path


def test_the_search_order_is_option_env_cwd_user_then_shipped(places, tmp_path, monkeypatch):
    work, user = places
    assert find_config().origin == FROM_PACKAGE
    _cfg(user / "machine.cfg", -190)
    assert find_config().path == user / "machine.cfg" and find_config().origin == FROM_USER
    _cfg(work / "machine.cfg", -180)
    assert find_config().origin == FROM_CWD and find_config().path.resolve() == (work / "machine.cfg").resolve()
    named = _cfg(tmp_path / "elsewhere" / "m.cfg", -170)
    monkeypatch.setenv(ENV_VAR, str(named))
    assert find_config().path == named and find_config().origin == FROM_ENV
    assert find_config(tmp_path / "x.cfg").origin == FROM_OPTION  # as given, even when missing
    # and each is what the loader reads
    for expected, choice in ((-170, find_config()), (-180, find_config(work / "machine.cfg"))):
        assert load_machine(choice.path).platform.tool_offset_m[2] == pytest.approx(expected * 1e-3)


def test_a_missing_file_named_by_the_environment_is_an_error_not_a_fall_through(places, monkeypatch, capsys):
    work, _ = places
    _cfg(work / "machine.cfg", -180)
    monkeypatch.setenv(ENV_VAR, str(work / "typo.cfg"))
    with pytest.raises(ConfigError, match=rf"typo\.cfg: no such file \(named by \${ENV_VAR}\)"):
        find_config()
    assert main(["config"]) == 1
    assert f"typo.cfg: no such file (named by ${ENV_VAR})" in capsys.readouterr().err


def test_commands_work_outside_the_repository_on_the_shipped_default(places, capsys):
    work, _ = places
    g = work / "part.gcode"
    g.write_text("G28\nG1 X10 Y5 F3000\n")
    assert main(["plan", str(g), "--json"]) == 0  # before: "machine.cfg: cannot read the machine configuration"
    capsys.readouterr()
    assert main(["config"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first == f"configuration: {shipped_default()} (from {FROM_PACKAGE}; `cdpr-printer init` writes a copy " \
                    "to edit)"


def test_config_says_which_file_it_used_and_why(places, capsys):
    work, user = places
    _cfg(user / "machine.cfg", -190)
    assert main(["config"]) == 0
    assert capsys.readouterr().out.splitlines()[0] == f"configuration: {user / 'machine.cfg'} (from {FROM_USER})"
    assert main(["config", "--json", "--config", str(user / "machine.cfg")]) == 0
    out = capsys.readouterr()
    assert out.err.strip() == f"configuration: {user / 'machine.cfg'} (from {FROM_OPTION})"
    assert out.out.lstrip().startswith("{")  # stdout stays pure JSON


def test_init_writes_the_shipped_copy_and_refuses_to_overwrite(places, capsys):
    work, user = places
    assert main(["init"]) == 0
    written = user / "machine.cfg"
    assert written.read_bytes() == (ROOT / "machine.cfg").read_bytes()
    assert find_config().path == written  # found from anywhere from now on
    written.write_text(written.read_text() + "# my edits\n")
    capsys.readouterr()
    assert main(["init"]) == 1
    assert "already exists" in capsys.readouterr().err and written.read_text().endswith("# my edits\n")
    assert main(["init", "--force"]) == 0
    assert written.read_bytes() == (ROOT / "machine.cfg").read_bytes()
    # into a directory of the user's choice, made if needed
    target = init_config(work / "printers" / "cabfab")
    assert target == work / "printers" / "cabfab" / "machine.cfg" and load_machine(target).platform.name == "init_x"
    (work / "plain").write_text("")
    with pytest.raises(ConfigError, match="plain: is not a directory"):
        init_config(work / "plain")


def test_calibrate_never_writes_into_the_shipped_default(places):
    # every calibrate step that writes (--write-config) goes through this one guard
    from types import SimpleNamespace

    from cdpr_printer.cli import calibrate

    before = shipped_default().read_bytes()
    args = SimpleNamespace(write_config=True, config=str(shipped_default()), json=None)
    with pytest.raises(ConfigError, match="shipped with cdpr-printer is not written to; `cdpr-printer init`"):
        calibrate._write(args, {"motion.max_velocity": 1.0}, [])
    assert shipped_default().read_bytes() == before
    # the repository's own machine.cfg (which the package file links to) stays writable
    assert not is_shipped_default(ROOT / "machine.cfg")


def test_the_shipped_default_is_the_repositorys_machine_cfg():
    # one source of truth: the package's file is the repository's (a link in the source tree)
    assert shipped_default().read_bytes() == (ROOT / "machine.cfg").read_bytes()
    assert shipped_default().is_relative_to(ROOT / "cdpr_printer")
    # and pyproject ships it as package data
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    globs = project["tool"]["setuptools"]["package-data"]["cdpr_printer"]
    rel = shipped_default().relative_to(ROOT / "cdpr_printer").as_posix()
    assert any(fnmatch.fnmatch(rel, g) for g in globs), (rel, globs)


def test_the_package_build_carries_the_file_itself(tmp_path):
    """setuptools' build_py (what `pip install .` runs to lay out the package), on a copy of the source tree with
    its link kept, puts machine.cfg's bytes into the built package, not a link."""
    import shutil

    src = tmp_path / "src"
    shutil.copytree(ROOT, src, symlinks=True,
                    ignore=shutil.ignore_patterns(".git", "__pycache__", "*.egg-info", "build", "dist", "tests"))
    assert (src / "cdpr_printer" / "data" / "machine.cfg").is_symlink()
    out = tmp_path / "lib"
    r = subprocess.run([sys.executable, "-c", "from setuptools import setup; setup()", "-q", "build_py",
                        "--build-lib", str(out)], cwd=src, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    built = out / "cdpr_printer" / "data" / "machine.cfg"
    assert not built.is_symlink() and built.read_bytes() == (ROOT / "machine.cfg").read_bytes()
