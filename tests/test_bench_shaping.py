"""tools/bench_shaping.py without the twin: the cases as machine.cfg edits the loader checks, and item 4's checks."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from cdpr_printer.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("bench_shaping", ROOT / "tools" / "bench_shaping.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def rows(t_b, t_d, vib_a, vib_c, vib_d, missing=()):
    out = []
    for case, t, v in (("a", 10.0, vib_a), ("b", t_b, 9.0), ("c", 10.0, vib_c), ("d", t_d, vib_d)):
        status = "not available: x" if case in missing else "ok"
        out.append({"platform": "optim", "target": "disc", "case": case, "status": status, "print_time_s": t,
                    "vibration_rms_um": v})
    return out


def results(checked):
    return [c["result"] for c in checked]


def test_item_4s_checks_pass_at_their_bounds_and_fail_beyond():
    # (d) 2 % slower than (b) is still within 2 %; its vibration equal to (a)'s passes, equal to (c)'s does not
    assert results(bench.check_targets(rows(100.0, 102.0, 5.0, 6.0, 5.0))) == ["PASS", "PASS", "PASS"]
    assert results(bench.check_targets(rows(100.0, 102.1, 4.9, 5.0, 5.0))) == ["FAIL", "FAIL", "FAIL"]


def test_a_missing_case_makes_its_checks_not_applicable_not_failed():
    got = bench.check_targets(rows(100.0, 101.0, 5.0, 6.0, 4.0, missing=("c",)))
    assert results(got) == ["PASS", "PASS", "n/a (case c not available)"]
    assert all(c["result"].startswith("n/a") for c in bench.check_targets(rows(1, 1, 1, 1, 1, missing=("d",))))
    only_a = [r for r in rows(1, 1, 1, 1, 1) if r["case"] == "a"]  # --cases a: the others were not asked for
    assert results(bench.check_targets(only_a))[0] == "n/a (case b not run, d not run)"


def test_the_cases_are_machine_cfg_edits_the_loader_checks():
    text = (ROOT / "machine.cfg").read_text()
    a, _ = bench.case_machine(text, "machine.cfg", "optim", "a", "mzv", 12.0, 0.1)
    b, note = bench.case_machine(text, "machine.cfg", "optim", "b", "mzv", 12.0, 0.1)
    assert a.motion.max_jerk_m_s3 == pytest.approx(50.0)  # issue 17's 50 000 mm/s³, whatever machine.cfg says
    assert a.input_shaper.kind == "none"
    # no jerk limit: `none` where the loader knows it (its representation is the shaper branch's), else the
    # 10⁹ mm/s³ fallback, which the note names
    if "1e+09" in note:
        assert b.motion.max_jerk_m_s3 == pytest.approx(1e6)
    else:
        assert b.motion.max_jerk_m_s3 != pytest.approx(50.0)
    with pytest.raises(ConfigError, match="machine.cfg"):  # a refused edit: the loader's one-line message
        bench.case_machine(text, "machine.cfg", "optim", "c", "no-such-shaper", 12.0, 0.1)


def test_max_rounding_goes_to_case_d_only():
    text = (ROOT / "machine.cfg").read_text()
    c, _ = bench.case_machine(text, "machine.cfg", "optim", "c", "mzv", 12.0, 0.1, max_rounding_um=2.5)
    d, _ = bench.case_machine(text, "machine.cfg", "optim", "d", "mzv", 12.0, 0.1, max_rounding_um=2.5)
    assert d.input_shaper.max_rounding_m == pytest.approx(2.5e-6) and d.input_shaper.freq_hz is None
    assert c.input_shaper.max_rounding_m is None


def test_the_cases_do_not_take_machine_cfgs_shaper():
    # machine.cfg ships case d compensated and limited; the bench's cases set compensate and max_rounding
    # themselves, so (c) and (d) are what their flags say on any machine.cfg
    text = (ROOT / "machine.cfg").read_text()
    assert "max_jerk: none" in text and "compensate: true" in text  # the shipped default this test is about
    for case in "cd":
        plain, _ = bench.case_machine(text, "machine.cfg", "optim", case, "mzv", 12.0, 0.1)
        comp, _ = bench.case_machine(text, "machine.cfg", "optim", case, "mzv", 12.0, 0.1, compensate=True)
        assert plain.input_shaper.kind == "mzv" and not plain.input_shaper.compensate
        assert plain.input_shaper.max_rounding_m is None
        assert comp.input_shaper.compensate and comp.input_shaper.max_rounding_m is None
        assert plain.motion.max_jerk_m_s3 != pytest.approx(50.0)
