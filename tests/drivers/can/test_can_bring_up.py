"""Pointing malc at CAN motors for the first time: the config of a driver, gains the motors
cannot carry, an emulator left on while a real bus is named, and a bus that does not open, each
said once, in one line, before anything is made or moved."""

from __future__ import annotations

import errno
import tomllib
from pathlib import Path

import pytest

from drivers.can.config import CanBusConfig, MitCanConfig
from drivers.can.driver import open_checks
from runtime.config import config_from_dict
from tests.helpers.can_runs import can_config, malc_run


def mit_can_keys(cls: type = MitCanConfig) -> set[str]:
    import dataclasses

    return {f.name for f in dataclasses.fields(cls)}


def test_malc_config_prints_the_driver_it_is_asked_for_with_every_key(malc):
    result = malc("config", "--driver", "mit-can")
    assert result.returncode == 0, result.stderr
    document = tomllib.loads(result.stdout)
    assert document["driver"]["name"] == "mit-can"
    assert set(document["driver"]["mit_can"]) == mit_can_keys()
    # every key under its comment (what it does, its unit and range)
    assert "# CAN id of each joint's motor" in result.stdout
    # The default's gains cannot be sent to these motors: said once, on stderr, with the start.
    (note,) = result.stderr.strip().splitlines()
    assert note.startswith("malc config: note: as printed, malc run would refuse it: "
                           "learning.kd[0]: 30 exceeds the range of motor AK10-9 (0..5)")
    assert note.endswith("start from a config made for these motors: "
                         "malc config can-emulated > my-can.toml")
    assert "the motor models are driver.mit_can.models" in note


def test_malc_config_of_a_driver_that_carries_the_gains_says_nothing_more(malc):
    result = malc("config", "can-emulated", "--driver", "sim")
    assert result.returncode == 0 and result.stderr == ""
    assert tomllib.loads(result.stdout)["driver"]["name"] == "sim"
    config = config_from_dict(tomllib.loads(result.stdout))
    assert config.learning.kd == [5.0, 2.0]  # can-emulated's, switched to the sim driver


def test_the_default_template_says_how_to_see_another_drivers_keys(malc):
    result = malc("config")
    (line,) = [x for x in result.stdout.splitlines() if x.startswith("# another driver's keys: ")]
    assert "`malc config --driver mit-can`" in line and "--driver sim`" not in line
    assert malc("config", "--driver", "warp-drive").returncode == 2


def test_a_real_interface_with_the_emulator_on_is_refused(tmp_path):
    config = can_config(tmp_path, "").read_text().replace(
        'interface = "virtual"', 'interface = "socketcan"')
    path = tmp_path / "arm.toml"
    path.write_text(config)
    code, _, err = malc_run(tmp_path, str(path), "--fast", json=False)
    assert code == 2
    assert err.strip().splitlines() == [
        "malc: error: driver.mit_can.interface: 'socketcan' names a real bus, but "
        "driver.mit_can.emulator = true answers with motors emulated in this process and "
        "sends nothing on socketcan:malc-can-emulated: set emulator = false to drive the motors "
        "there, or leave interface empty to emulate them"
    ]
    assert not (tmp_path / "logs").exists()


def test_an_interface_on_the_command_line_drives_that_bus_not_the_emulator(tmp_path):
    # --interface names the bus to drive (the emulator goes off): here there is none to open.
    code, lines, err = malc_run(tmp_path, str(can_config(tmp_path)), "--interface", "socketcan",
                                "--channel", "malcnone1", "--fast")
    assert code == 2, err
    (line,) = err.strip().splitlines()
    assert line.startswith("malc: error: mit-can: cannot open CAN bus socketcan:malcnone1: ")
    assert lines == [] and not (tmp_path / "logs").exists()


def test_a_real_channel_name_with_the_emulator_on_is_said_loudly(tmp_path):
    code, lines, err = malc_run(tmp_path, str(can_config(tmp_path)), "--channel", "can0",
                                "--fast", "--trials", "1")
    assert code == 0, err
    header, note = err.splitlines()[:2]  # the header first, then the note, before any trial
    assert "driver mit-can on malc-emulator:can0" in header
    assert note == ("malc: note: driver.mit_can.emulator = true: the motors on channel can0 "
                     "are EMULATED in this process (interface malc-emulator); nothing is sent "
                     "on a real CAN bus (emulator = false drives real motors)")
    assert lines[-1]["trials"] == 1


def test_the_emulators_own_channel_needs_no_note(tmp_path):
    text = can_config(tmp_path).read_text().replace('channel = "malc-can-emulated"', "")
    path = tmp_path / "arm.toml"
    path.write_text(text)
    code, _, err = malc_run(tmp_path, str(path), "--fast", "--trials", "1")
    assert code == 0, err
    assert "EMULATED" not in err and "driver mit-can on malc-emulator:malc0" in err


def real_bus_config(tmp_path: Path, channel: str) -> Path:
    text = can_config(tmp_path).read_text()
    text = text.replace("emulator = true", "emulator = false").replace(
        'interface = "virtual"', 'interface = "socketcan"').replace(
        'channel = "malc-can-emulated"', f'channel = "{channel}"')
    path = tmp_path / "real.toml"
    path.write_text(text)
    return path


def test_a_bus_that_cannot_open_is_a_setup_error_before_anything_is_made(tmp_path):
    # No such interface on any host: where the kernel has SocketCAN it is "no such device",
    # where it has none (this kind of VM) "address family not supported". Either is exit 2.
    code, lines, err = malc_run(tmp_path, str(real_bus_config(tmp_path, "malcnone0")), "--fast")
    assert code == 2, err
    (line,) = err.strip().splitlines()
    assert line.startswith("malc: error: mit-can: cannot open CAN bus socketcan:malcnone0: ")
    assert ("this system has no SocketCAN: load it (sudo modprobe can_raw)" in line
            or "no network interface malcnone0: `ip link show` lists them" in line), line
    assert "Traceback" not in err and lines == []
    assert not (tmp_path / "logs").exists()  # no folder, no header: nothing was started


@pytest.mark.parametrize(("interface", "code", "expected"), [
    ("socketcan", errno.EAFNOSUPPORT, "this system has no SocketCAN: load it (sudo modprobe "
     "can_raw), or on a container or VM give it the host's CAN interface"),
    ("socketcan", errno.ENODEV, "no network interface can1: `ip link show` lists them; plug "
     "the adapter in (dmesg says what the kernel saw), or for a test: sudo ip link add dev can1 "
     "type vcan && sudo ip link set can1 up"),
    ("socketcan", errno.EPERM, "check: `ip -details link show can1` (up, bitrate 500000?), "
     "then sudo ip link set can1 up type can bitrate 500000"),
    ("pcan", None, "check: the interface name ('pcan', as python-can names it), the channel "
     "('can1'), that the adapter is plugged in and its vendor driver installed, and the bit rate "
     "(500000 bit/s, every node alike)"),
])
def test_the_checks_to_try_fit_the_failure(interface, code, expected):
    bus = CanBusConfig(interface=interface, channel="can1", bitrate=500_000, motor_ids=[1])
    failure = OSError(code, "refused") if code is not None else OSError("no library")
    assert open_checks(bus, failure) == expected
