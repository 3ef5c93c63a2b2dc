"""The state files (home.json, job.json, sim_world.json): typed, refused by name when damaged or foreign, never
used then, written atomically; and the commands that read them end with one located line, not a traceback."""

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cdpr_printer.cli.main import main
from cdpr_printer.config.loader import load_machine, parse_machine
from cdpr_printer.errors import CdprError, ConfigError
from cdpr_printer.host.homing import HOME_KIND, HOME_VERSION, load_home
from cdpr_printer.host.job import JOB_KIND, JOB_VERSION, load_job
from cdpr_printer.host.state_files import StateMismatch, machine_fingerprint, write_atomic
from cdpr_printer.launch import make_host
from cdpr_printer.model.robot import CableRobot

ROOT = Path(__file__).resolve().parent.parent
CFG = ROOT / "machine.cfg"
MACHINE = load_machine(CFG)
ROBOT = CableRobot(MACHINE)

# values no field of a state file may hold at the top level: each is the wrong type or shape for every key
BAD_VALUES = [None, True, []]


def _gcode(path: Path) -> Path:
    path.write_text("G28\nG1 X5 Y5 F3000\nG1 X0 Y0\n")
    return path


def _payload(path: Path) -> dict:
    data = json.loads(path.read_text())
    return {k: v for k, v in data.items() if k not in ("kind", "version")}


@pytest.fixture(scope="module")
def used_state(tmp_path_factory) -> Path:
    """A state directory a simulated machine has run in (home.json and sim_world.json) and a stopped print
    left its job in (job.json)."""
    d = tmp_path_factory.mktemp("state")
    g = d / "part.gcode"
    g.write_text("G28\n" + "".join(f"G1 X{5 + i} Y{i % 3} F3000\n" for i in range(30)))
    h = make_host(MACHINE, d)
    h.start()
    try:
        h.progress_fn = lambda off, total, line, layer, t: line > 5 and h.request_stop("test stop")
        with pytest.raises(CdprError):
            h.run_file(g)
    finally:
        h.close()
    for name in ("home.json", "sim_world.json", "job.json"):
        assert (d / name).exists(), name
    return d


def _copy_state(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("home.json", "sim_world.json", "job.json"):
        (dst / name).write_bytes((src / name).read_bytes())
    return dst


def _print(state: Path, gfile: Path, *extra) -> int:
    return main(["print", str(gfile), "--config", str(CFG), "--state-dir", str(state), "--quiet",
                 "--log", str(state / "run.log"), *extra])


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and "Traceback" not in err
    return lines[0]


# --- end to end: a damaged file stops the command before anything moves --------------------------------------

@pytest.mark.parametrize("name, edit, says", [
    ("home.json", lambda d: d.update(offsets_rad=d["offsets_rad"][:2]),
     r"home\.json: offsets_rad has 2 values, it needs one per cable: 8"),
    ("home.json", lambda d: d.pop("offsets_rad"), r"home\.json: offsets_rad is missing"),
    ("sim_world.json", lambda d: d.update(encoder_rad="x"), r"sim_world\.json: encoder_rad = 'x' is not a list"),
    ("sim_world.json", lambda d: d.update(encoder_rad=d["encoder_rad"][:5]),
     r"sim_world\.json: encoder_rad has 5 values, it needs one per drive axis: 9"),
])
def test_a_damaged_state_file_stops_print_naming_the_file_and_key(used_state, tmp_path, capsys, name, edit, says):
    state = _copy_state(used_state, tmp_path / "s")
    (state / "job.json").unlink()
    data = _payload(state / name)
    edit(data)
    write_atomic(state / name, *_kind_version(used_state / name), data)
    before = {n: (state / n).read_bytes() for n in ("home.json", "sim_world.json")}
    assert _print(state, _gcode(tmp_path / "p.gcode")) == 1
    line = _one_error_line(capsys.readouterr().err)
    assert str(state / name) in line
    assert re.search(says, line), line
    # refused, never used: neither file was rewritten (the simulated encoders did not move), none deleted
    assert {n: (state / n).read_bytes() for n in before} == before
    assert line[len("error: "):] in (state / "run.log").read_text()  # and logged


def _kind_version(path: Path) -> tuple[str, int]:
    d = json.loads(path.read_text())
    return d["kind"], d["version"]


def test_print_resume_with_a_job_state_without_pose_is_one_line_naming_it(used_state, tmp_path, capsys):
    state = _copy_state(used_state, tmp_path / "s")
    data = _payload(state / "job.json")
    data.pop("pose")
    write_atomic(state / "job.json", JOB_KIND, JOB_VERSION, data)
    g = Path(data["file"])
    world = (state / "sim_world.json").read_bytes()
    assert _print(state, g, "--resume", "--no-check") == 1
    line = _one_error_line(capsys.readouterr().err)
    assert line == f"error: {state / 'job.json'}: pose is missing"
    assert (state / "sim_world.json").read_bytes() == world  # refused before the machine started


# --- every key of every file is checked ---------------------------------------------------------------------

@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_any_top_level_key_of_home_or_job_missing_or_mistyped_is_refused(used_state, data):
    name = data.draw(st.sampled_from(["home.json", "job.json"]))
    path = used_state / name
    kind, version = _kind_version(path)
    payload = _payload(path)
    keys = sorted(k for k in payload if k != "machine")  # home.json's "machine" is the config's path, for people
    key = data.draw(st.sampled_from(keys))
    if data.draw(st.booleans()):
        payload.pop(key)
    else:
        payload[key] = data.draw(st.sampled_from(BAD_VALUES))
    tmp = used_state / f"mutated-{name}"
    write_atomic(tmp, kind, version, payload)
    with pytest.raises(ConfigError) as e:
        load_home(tmp, ROBOT) if name == "home.json" else load_job(tmp, MACHINE)
    assert str(e.value).startswith(f"{tmp}: ") and key in str(e.value)


@pytest.mark.parametrize("section", ["gcode_state", "retraction"])
def test_every_key_of_the_job_states_gcode_state_and_retraction_is_checked(used_state, tmp_path, section):
    base = _payload(used_state / "job.json")
    for key in base[section]:
        for edit in ("drop", None, []):
            payload = json.loads(json.dumps(base))
            if edit == "drop":
                payload[section].pop(key)
            else:
                payload[section][key] = edit
            path = tmp_path / "job.json"
            write_atomic(path, JOB_KIND, JOB_VERSION, payload)
            with pytest.raises(ConfigError, match=rf"job\.json: {section}\.{key} "):
                load_job(path, MACHINE)


def test_a_non_finite_number_is_refused(used_state, tmp_path):
    # Python's json writes and reads NaN; a state file must not carry one into the model
    text = (used_state / "home.json").read_text()
    data = json.loads(text)
    data["offsets_rad"][3] = float("nan")
    path = tmp_path / "home.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match=r"home\.json: cannot read .*NaN"):
        load_home(path, ROBOT)


def test_the_files_written_read_back(used_state):
    assert load_home(used_state / "home.json", ROBOT).shape == (8,)
    job = load_job(used_state / "job.json", MACHINE)
    assert job.pose.shape == (6,) and job.line > 5


# --- the machine a file belongs to ----------------------------------------------------------------------------

def _machine_with(edit) -> object:
    d = yaml.safe_load(CFG.read_text())
    edit(d)
    return parse_machine(yaml.safe_dump(d), "edited.cfg")


def test_the_fingerprint_follows_the_cables_axes_and_platform_not_the_speeds():
    def move_pulley(d):
        d["cables"][2]["pulley"]["position"][0] += 1.0  # 1 mm

    def renode(d):
        nodes = d["bus"]["nodes"]
        nodes["cable1"]["node"], nodes["cable2"]["node"] = nodes["cable2"]["node"], nodes["cable1"]["node"]

    def faster(d):
        d["motion"]["max_velocity"] = 200

    def reference(d):
        d["tension"]["reference"] = 25

    same = machine_fingerprint(MACHINE)
    assert machine_fingerprint(load_machine(CFG)) == same  # a fresh read of the same file
    assert machine_fingerprint(_machine_with(faster)) == same
    assert machine_fingerprint(_machine_with(reference)) == same
    for edit in (move_pulley, renode):
        assert machine_fingerprint(_machine_with(edit)) != same, edit.__name__
    assert machine_fingerprint(load_machine(CFG, platform="optim")) != same


def test_a_home_calibration_of_a_machine_with_a_moved_pulley_is_refused(used_state):
    def move_pulley(d):
        d["cables"][2]["pulley"]["position"][0] += 1.0

    moved = CableRobot(_machine_with(move_pulley))
    with pytest.raises(StateMismatch, match=r"home\.json: calibrated for another machine .*HOME_CALIBRATE"):
        load_home(used_state / "home.json", moved)


def test_a_job_stopped_on_another_machine_is_not_resumed(used_state):
    optim = load_machine(CFG, platform="optim")
    with pytest.raises(StateMismatch, match=r"job\.json: a job stopped for another machine"):
        load_job(used_state / "job.json", optim)
    load_job(used_state / "job.json", MACHINE)  # its own reads


def test_old_unstamped_files_are_refused_by_version(used_state, tmp_path):
    payload = _payload(used_state / "home.json")
    payload.pop("machine_id")
    write_atomic(tmp_path / "home.json", HOME_KIND, 1, payload)
    with pytest.raises(ConfigError, match=rf"home\.json: .*version 1, this cdpr-printer reads version {HOME_VERSION}"):
        load_home(tmp_path / "home.json", ROBOT)


# --- atomic writes, unwritable places -----------------------------------------------------------------------------

def test_a_write_that_fails_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "home.json"
    write_atomic(path, "k", 1, {"a": 1})
    old = path.read_bytes()

    def full_disk(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(CdprError, match=rf"^{tmp_path / 'home.json'}: cannot write the k file: No space left"):
        write_atomic(path, "k", 1, {"a": 2})
    assert path.read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["home.json"]


def test_a_state_file_under_a_plain_file_is_a_located_error(tmp_path):
    (tmp_path / "plain").write_text("")
    with pytest.raises(CdprError, match=r"plain/home\.json: cannot write the k file: .*plain is not a directory"):
        write_atomic(tmp_path / "plain" / "home.json", "k", 1, {"a": 1})


def test_the_simulated_world_saved_is_stamped_with_its_machine(used_state):
    data = json.loads((used_state / "sim_world.json").read_text())
    assert data["machine_id"] == machine_fingerprint(MACHINE)
    assert np.isfinite(data["encoder_rad"]).all() and len(data["encoder_rad"]) == len(MACHINE.bus.axes)
