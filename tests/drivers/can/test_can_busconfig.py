"""python-can's conventions: the bus comes from python-can's own configuration (environment,
``~/.canrc``) when the config does not name it, and ``--interface/--channel/--bitrate``
override both."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import uuid
from pathlib import Path

import numpy as np
import pytest

from drivers.base import JointCommand, JointState
from drivers.can.driver import resolve_bus
from runtime.cli.emulate import bus_of, serve
from runtime.config import load_config
from runtime.control.hardware import build_driver
from runtime.errors import BadInput
from tests.helpers.can_runs import can_config, malc_run

UNNAMED = ("driver.mit_can.interface", "driver.mit_can.channel", "driver.mit_can.bitrate")


@pytest.fixture
def canless(monkeypatch, tmp_path):
    """No python-can configuration at all: no CAN_* variables, an empty home (no ~/.canrc)."""
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)  # no ./can.ini either
    return monkeypatch


def unnamed(**changes):
    config = load_config("can-emulated")
    return config.replace(**{UNNAMED[0]: "", UNNAMED[1]: "", UNNAMED[2]: 0, **changes})


def test_the_environment_names_the_bus_a_config_leaves_unset(canless):
    # A real bus (no in-process emulator in the driver), named only by python-can's variables;
    # an emulator serves that bus as a motor would.
    name = f"env-{uuid.uuid4().hex[:8]}"
    canless.setenv("CAN_INTERFACE", "virtual")
    canless.setenv("CAN_CHANNEL", name)
    canless.setenv("CAN_BITRATE", "500000")
    config = unnamed(**{"driver.mit_can.emulator": False, "driver.mit_can.max_missed": 1000,
                        "driver.mit_can.reply_timeout_us": 100_000,
                        "driver.mit_can.enable_timeout_ms": 5_000})
    stop, ready = threading.Event(), threading.Event()
    server = threading.Thread(target=serve, args=(config, "virtual", name, stop),
                              kwargs={"on_ready": lambda _: ready.set()})
    server.start()
    try:
        assert ready.wait(30)
        driver = build_driver(config)
        assert driver.bus_name == f"virtual:{name}" and driver.settings.bitrate == 500_000
        with driver:
            driver.enable()
            state = JointState.zeros(2)
            hold = JointCommand(np.zeros(2), np.zeros(2), np.array([100.0, 40.0]),
                                np.array([5.0, 2.0]), np.zeros(2))
            for _ in range(20):
                driver.read(state)
                driver.write(hold)
            assert driver.missed_replies == 0  # the motors on that bus answered
    finally:
        stop.set()
        server.join(10)


def test_the_config_wins_over_python_cans_configuration_key_by_key(canless):
    canless.setenv("CAN_INTERFACE", "virtual")
    canless.setenv("CAN_CHANNEL", "from-env")
    mc = unnamed(**{"driver.mit_can.channel": "can7",
                    "driver.mit_can.emulator": False}).driver.settings
    resolved = resolve_bus(mc)
    assert (resolved.interface, resolved.channel, resolved.bitrate) == ("virtual", "can7",
                                                                        1_000_000)
    (Path.home() / ".canrc").write_text(
        "[default]\ninterface = virtual\nchannel = rc0\nbitrate = 250000\n")
    canless.delenv("CAN_CHANNEL")
    resolved = resolve_bus(unnamed(**{"driver.mit_can.emulator": False}).driver.settings)
    assert (resolved.channel, resolved.bitrate) == ("rc0", 250_000)  # ~/.canrc, as can.Bus()


def test_a_real_bus_named_nowhere_is_one_line_saying_where_to_name_it(canless):
    with pytest.raises(BadInput, match=r"driver.mit_can.interface: not named for a real bus: "
                                       r"set driver.mit_can.interface, pass --interface, or "
                                       r"name it in python-can's configuration \(CAN_INTERFACE"):
        resolve_bus(unnamed(**{"driver.mit_can.emulator": False}).driver.settings)
    # The emulator needs no interface; its bus is malc0 at 1 Mbit/s unless named.
    emulated = resolve_bus(unnamed().driver.settings)
    assert (emulated.channel, emulated.bitrate) == ("malc0", 1_000_000)
    with pytest.raises(BadInput, match="driver.mit_can.interface: cannot use 'nosuchcan'"):
        resolve_bus(unnamed(**{"driver.mit_can.interface": "nosuchcan"}).driver.settings)


def test_emulate_takes_python_cans_bus_but_never_an_in_process_one(canless):
    config = unnamed()
    # Nothing named: malc-local (between processes), on the emulated default channel.
    assert bus_of(config, None, None) == ("malc-local", "malc0", 1_000_000)
    canless.setenv("CAN_INTERFACE", "socketcan")
    canless.setenv("CAN_CHANNEL", "vcan3")
    assert bus_of(config, None, None) == ("socketcan", "vcan3", 1_000_000)
    assert bus_of(config, None, "vcan9", 500_000) == ("socketcan", "vcan9", 500_000)
    canless.setenv("CAN_INTERFACE", "virtual")  # python-can's virtual bus is in-process only
    assert bus_of(config, None, None)[:2] == ("malc-local", "malc0")


def test_run_flags_name_the_bus_and_the_header_says_which(tmp_path):
    config = can_config(tmp_path)
    name = f"flag-{uuid.uuid4().hex[:8]}"
    code, _, stderr = malc_run(tmp_path, str(config), "--fast", "--trials", "1",
                               "--channel", name, "--bitrate", "500000", json=False)
    assert code == 0, stderr
    assert f"driver mit-can on malc-emulator:{name}, lockstep" in stderr.splitlines()[0]
    code, _, stderr = malc_run(tmp_path, "--fast", "--trials", "1", "--interface", "socketcan")
    assert code == 2 and stderr.strip() == (
        "malc: error: --interface: only for the mit-can driver (driver.name is 'sim')")


def test_the_environment_reaches_a_run_through_the_command_line(tmp_path):
    config = tmp_path / "arm.toml"
    text = can_config(tmp_path).read_text()
    config.write_text("\n".join(line for line in text.splitlines()
                                if not line.startswith(("interface =", "channel ="))))
    name = f"env-{uuid.uuid4().hex[:8]}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    done = subprocess.run(
        [sys.executable, "-m", "runtime", "run", str(config), "--fast", "--trials", "1",
         "--no-status", "--logs", str(tmp_path / "logs")],
        capture_output=True, text=True, timeout=300,
        env={**env, "CAN_CHANNEL": name, "HOME": str(tmp_path)}, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert f"driver mit-can on malc-emulator:{name}," in done.stderr.splitlines()[0]


def test_a_resumed_run_takes_the_bus_flags_too(tmp_path):
    code, _, stderr = malc_run(tmp_path, str(can_config(tmp_path)), "--fast", "--trials", "1",
                               json=False)
    assert code == 0, stderr
    (run_dir,) = (tmp_path / "logs").iterdir()
    name = f"moved-{uuid.uuid4().hex[:8]}"
    done = subprocess.run(
        [sys.executable, "-m", "runtime", "run", "--resume", str(run_dir), "--fast", "--trials",
         "1", "--no-status", "--channel", name],
        capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"driver mit-can on malc-emulator:{name}," in done.stderr.splitlines()[0]
