"""Bus budget arithmetic against hand-computed frames, and the refusal to start."""

import json
from dataclasses import replace

import pytest
from machines import machine_dict, machine_text

from cdpr_printer.bus import budget as bus_budget
from cdpr_printer.bus.budget import bus_loads, cyclic_frames
from cdpr_printer.cli.main import main
from cdpr_printer.config.machine import Bus, BusChannel, DriveAxis
from cdpr_printer.errors import ConfigError

CLASSIC = BusChannel(name="can0", interface="virtual", channel="can0", bitrate=1_000_000, fd=False,
                     data_bitrate=0)
FD = BusChannel(name="can0", interface="virtual", channel="can0", bitrate=1_000_000, fd=True,
                data_bitrate=5_000_000)


def make_bus(channel=CLASSIC, period_s=0.004, feedforward="interpolator", n=9) -> Bus:
    axes = tuple(DriveAxis(axis=f"a{k}", node_id=k + 1, channel="can0", counts_per_rev=2**20, direction=1)
                 for k in range(n))
    return Bus(period_s=period_s, channels=(channel,), axes=axes, load_ceiling=0.8,
               velocity_feedforward=feedforward, following_error_window_rad=0.05, heartbeat_period_s=0.1,
               heartbeat_timeout_s=0.25, sdo_timeout_s=0.3, state_timeout_s=1.0, simulated=True,
               sim_process=False)


def test_classic_frames_match_the_hand_count():
    # 0 bytes: SOF..CRC delimiter etc. 44 bits + 3 IFS, 34 stuffable bits -> 8 stuff bits
    assert bus_budget.classic_frame_bits(0) == 55
    # 6 bytes: 48 + 47, 82 stuffable bits -> 20 stuff bits
    assert bus_budget.classic_frame_bits(6) == 115
    assert bus_budget.classic_frame_bits(8) == 135
    with pytest.raises(ValueError):
        bus_budget.classic_frame_bits(9)


def test_issue_example_2125_bits_and_471_hz():
    bits = 9 * 2 * bus_budget.classic_frame_bits(6) + bus_budget.classic_frame_bits(0)
    assert bits == 2125
    assert 1_000_000 / bits == pytest.approx(470.6, abs=0.1)


def test_fd_frames_and_the_1_khz_example():
    # 17 arbitration bits + 4 stuff + 12 tail at the nominal rate; 53 + 13 stuff + 21 CRC field + 6 fixed + 1
    assert bus_budget.fd_frame_bits(6) == (33, 94)
    assert bus_budget.fd_payload(10) == 12
    t = 18 * bus_budget.frame_time_s(6, FD) + bus_budget.frame_time_s(0, FD)
    assert 1 / t == pytest.approx(1028.6, abs=0.5)


def test_our_pdo_layout_and_its_load_at_4_ms():
    assert cyclic_frames(make_bus()) == [("RPDO1", 6), ("TPDO1", 8)]
    assert cyclic_frames(make_bus(feedforward="pdo")) == [("RPDO1", 6), ("RPDO2", 4), ("TPDO1", 8)]
    (load,) = bus_loads(make_bus())
    assert load.bits_per_cycle == 9 * (115 + 135) + 55
    # 9 drive heartbeats + the master's, 1 byte = 65 bits each, every 100 ms: 0.65 % of 1 Mbit/s
    assert bus_budget.classic_frame_bits(1) == 65
    assert load.heartbeat_load == pytest.approx(650e-6 / 0.1)
    assert load.load == pytest.approx(2305e-6 / 0.004 + 0.0065)
    assert load.fastest_period_s == pytest.approx(2305e-6 / (0.8 - 0.0065))
    (with_ff,) = bus_loads(make_bus(feedforward="pdo"))
    assert with_ff.bits_per_cycle == load.bits_per_cycle + 9 * bus_budget.classic_frame_bits(4)


def test_refusal_names_the_load_the_fastest_period_and_the_options():
    loads = bus_loads(make_bus(period_s=0.002))
    with pytest.raises(ConfigError) as err:
        bus_budget.check_budget(loads, 0.8)
    text = str(err.value)
    assert loads[0].load == pytest.approx(2305 / 2000 + 0.0065)
    assert "115.9 %" in text and "2.905 ms" in text and "heartbeats 0.65 %" in text
    assert "another channel" in text and "fits 6 of its 9 nodes" in text


def test_two_channels_halve_the_load():
    ch1 = replace(CLASSIC, name="can1", channel="can1")
    bus = make_bus(period_s=0.002)
    axes = tuple(replace(a, channel="can1") if k >= 5 else a for k, a in enumerate(bus.axes))
    bus = replace(bus, channels=(CLASSIC, ch1), axes=axes)
    loads = bus_loads(bus)
    assert [ld.nodes for ld in loads] == [(1, 2, 3, 4, 5), (6, 7, 8, 9)]
    bus_budget.check_budget(loads, 0.8)  # 5 nodes at 2 ms: 65 %, fits
    assert loads[0].bits_per_cycle == 5 * 250 + 55


def test_fd_fits_2_ms():
    (load,) = bus_loads(make_bus(channel=FD, period_s=0.002))
    assert load.load < 0.8
    bus_budget.check_budget([load], 0.8)


def test_heartbeats_alone_over_the_ceiling_are_named():
    bus = replace(make_bus(), heartbeat_period_s=0.0005)  # 10 heartbeats of 65 µs every 0.5 ms: 130 %
    (load,) = bus_loads(bus)
    assert load.fastest_period_s == float("inf") and load.as_dict()["fastest_period_ms"] is None
    with pytest.raises(ConfigError, match=r"no period is feasible: the heartbeats alone take 130\.0 %"):
        bus_budget.check_budget([load], 0.8)


def test_bus_info_prints_the_budget_and_exits_2_when_start_up_would_refuse(tmp_path, capsys):
    d = machine_dict()
    cfg = tmp_path / "machine.cfg"
    cfg.write_text(machine_text(d), encoding="utf-8")
    assert main(["bus-info", "--json", "--config", str(cfg)]) == 0
    out = json.loads(capsys.readouterr().out)
    (ch,) = out["channels"]
    assert ch["nodes"] == list(range(1, 10)) and ch["frames_per_cycle"] == 19 and ch["bits_per_cycle"] == 2305
    assert ch["heartbeat_load_percent"] == pytest.approx(1.3)  # 10 × 65 bits every 50 ms
    assert ch["load_percent"] == pytest.approx(57.625 + 1.3, abs=0.01) and out["refusal"] is None

    d["bus"]["period"] = 2
    cfg.write_text(machine_text(d), encoding="utf-8")
    assert main(["bus-info", "--config", str(cfg)]) == 2
    cap = capsys.readouterr()
    assert "load 116.5 % (heartbeats 1.30 %)" in cap.out
    assert "start-up would refuse" in cap.err and "fastest feasible period is 2.929 ms" in cap.err

    d["bus"]["heartbeat_period"] = 0.5  # ms: the heartbeats alone fill the channel
    d["bus"]["heartbeat_timeout"] = 2
    cfg.write_text(machine_text(d), encoding="utf-8")
    assert main(["bus-info", "--config", str(cfg)]) == 2
    cap = capsys.readouterr()
    assert "fastest period none" in cap.out and "no period is feasible" in cap.err
