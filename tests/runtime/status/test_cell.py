"""A cell: `malc router`, daemons that are its clients, and a monitor that joins late.

The acceptance runs twenty arms through one router (four real ``malc run --fast --forever``
daemons on a tiny config, sixteen status-only daemons: the daemon's own StatusPublisher in its
own process; twenty PyBullet processes would not fit two shared cores) and ten through two
routers. Marked ``cell``: ``pytest -m cell`` runs these, ``-m "not cell"`` leaves them out.
"""

from __future__ import annotations

import datetime
import io
import ipaddress
import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from runtime.errors import BadInput
from runtime.status.monitor import Picture, monitor_session, watch
from runtime.status.router import Router, router_config
from tests.helpers.cell import processes, router, start_light, start_run
from tests.helpers.malc import run_malc
from tests.helpers.zenoh_sessions import free_port, loopback, wait_for

pytestmark = pytest.mark.cell


def plain_client(connect: list[str], extra: dict | None = None) -> zenoh.Session:
    """A zenoh client of ``connect`` built with zenoh's own API, scouting off."""
    config = zenoh.Config()
    settings = {"mode": "client", "connect/endpoints": connect, "listen/endpoints": [],
                "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
                **(extra or {})}
    for key, value in settings.items():
        config.insert_json5(key, json.dumps(value))
    return zenoh.open(config)


def arms_known(session: zenoh.Session) -> dict[str, str | None]:
    """Arm -> its state, for every token the router knows (the state None if not answered)."""
    tokens = {str(r.ok.key_expr).split("/")[1] for r in session.liveliness().get(
        "malc/*/alive", timeout=2.0) if r.ok is not None}
    states = {}
    for reply in session.get("malc/*/status", timeout=2.0):
        if reply.ok is not None:
            message = json.loads(reply.ok.payload.to_bytes())
            states[message["arm"]] = message["state"]
    return {arm: states.get(arm) for arm in tokens}


@contextmanager
def watching(connect: list[str], zenoh_config: str = "") -> Iterator[tuple[Picture, io.StringIO]]:
    """``malc monitor --json`` in this process: its picture and what it printed."""
    out = io.StringIO()
    stop = threading.Event()
    with monitor_session(connect, zenoh_config=zenoh_config) as session:
        picture = Picture()
        thread = threading.Thread(target=watch, args=(session, picture, out),
                                  kwargs={"as_json": True, "until": stop.is_set})
        thread.start()
        try:
            yield picture, out
        finally:
            stop.set()
            thread.join(timeout=10)


def shown(picture: Picture, alive: bool | None) -> set[str]:
    """Arms whose row says ``alive`` (None: lost with a router) and that have a state."""
    return {r["arm"] for r in picture.rows() if r["alive"] is alive and r["state"]}


def printed(out: io.StringIO) -> list[dict]:
    return [json.loads(line) for line in out.getvalue().splitlines()]


def router_states(out: io.StringIO) -> list[tuple[str, bool]]:
    """The router lines the monitor printed so far: (endpoint, connected)."""
    return [(line["router"], line["connected"]) for line in printed(out) if "router" in line]


def test_twenty_arms_through_a_router_a_late_monitor_a_kill_and_a_router_restart(tmp_path):
    endpoint = loopback(free_port())
    reals = [f"real{i}" for i in range(4)]
    lights = [f"light{i:02d}" for i in range(16)]
    with router(endpoint) as first, processes() as started:
        started += [start_run(arm, [endpoint], tmp_path) for arm in reals]
        started += [start_light(arm, [endpoint]) for arm in lights]
        observer = plain_client([endpoint])
        try:
            # Every daemon up, its status answered: the real ones take seconds to import.
            wait_for(lambda: len({a for a, s in arms_known(observer).items() if s}) == 20,
                     timeout=120, step=0.5)
        finally:
            observer.close()
        assert all(p.popen.poll() is None for p in started), [p.err for p in started]

        began = time.monotonic()
        with watching([endpoint]) as (picture, out):
            wait_for(lambda: len(shown(picture, True)) == 20, timeout=10)
            joined = time.monotonic() - began
            print(f"monitor joined: all 20 arms in {joined * 1000:.0f} ms")
            assert joined < 1.0
            states = {r["arm"]: r["state"] for r in picture.rows()}
            assert all(states[a] == "learning" for a in lights)
            assert all(states[a] in ("resetting", "running", "learning", "converged")
                       for a in reals)

            # A killed daemon: gone within its lease, nobody else.
            started[0].popen.kill()
            killed = time.monotonic()
            wait_for(lambda: picture.arms["real0"].alive is False, timeout=5)
            gone = time.monotonic() - killed
            print(f"killed daemon shown gone in {gone * 1000:.0f} ms")
            assert gone < 1.5
            assert len(shown(picture, True)) == 19
            time.sleep(1.0)  # a death this close to a router's loss would count as the router's
            # The monitor prints a row when it changes, on its next redraw: said connected.
            wait_for(lambda: router_states(out) == [(endpoint, True)], timeout=5)

            # The router lost: shown as such, the arms lost with it, not gone.
            first.popen.kill()
            lost_at = time.monotonic()
            wait_for(lambda: [r["connected"] for r in picture.router_rows()] == [False])
            wait_for(lambda: len(shown(picture, None)) == 19)
            print(f"router loss shown in {(time.monotonic() - lost_at) * 1000:.0f} ms")
            assert shown(picture, False) == {"real0"}

            with router(endpoint):
                restarted = time.monotonic()
                wait_for(lambda: len(shown(picture, True)) == 19, timeout=30, step=0.05)
                back = time.monotonic() - restarted
                print(f"router restarted: 19 arms back in {back:.2f} s")
                wait_for(lambda: [r["connected"] for r in picture.router_rows()] == [True])
                assert shown(picture, False) == {"real0"}
                wait_for(lambda: len(router_states(out)) == 3, timeout=5)  # its next redraw
                # What it printed while the router was up: leaving these blocks stops the
                # router before the monitor, which may print that loss too (a CI run did).
                lines = printed(out)
    assert [(line["router"], line["connected"]) for line in lines if "router" in line] == [
        (endpoint, True), (endpoint, False), (endpoint, True)]
    arm_lines = [line for line in lines if "arm" in line]
    assert {line["arm"] for line in arm_lines if line["alive"] is False} == {"real0"}
    assert {line["arm"] for line in arm_lines if line["alive"] is None} == set(
        reals[1:] + lights)


def test_with_two_routers_one_can_die_and_the_monitor_loses_nothing(tmp_path):
    first, second = loopback(free_port()), loopback(free_port())
    with router(first) as router_a, router(second, connect=[first]), processes() as started:
        arms = [f"arm{i}" for i in range(8)]
        orders = [[first, second], [second, first]]
        started += [start_run(f"real{i}", orders[i], tmp_path) for i in range(2)]
        started += [start_light(arm, orders[i % 2]) for i, arm in enumerate(arms)]
        everyone = {"real0", "real1", *arms}
        observer = plain_client([second])
        try:
            wait_for(lambda: {a for a, s in arms_known(observer).items() if s} == everyone,
                     timeout=120, step=0.5)
        finally:
            observer.close()
        with watching([first, second]) as (picture, out):
            wait_for(lambda: shown(picture, True) == everyone, timeout=10)
            before = {r["arm"]: r["state"] for r in picture.rows()}
            router_a.popen.kill()
            killed = time.monotonic()
            samples, lost, back = [], 0, None
            while time.monotonic() - killed < 3.0:
                samples.append(shown(picture, False))
                lost = max(lost, len(shown(picture, None)))
                if back is None and lost and shown(picture, True) == everyone:
                    back = time.monotonic() - killed
                time.sleep(0.01)
            wait_for(lambda: shown(picture, True) == everyone)
            print(f"router A killed: {lost} rows shown lost at most, all back after "
                  f"{'-' if back is None else f'{back * 1000:.0f} ms'}")
            rows = {r["router"]: r["connected"] for r in picture.router_rows()}
            assert rows == {first: False, second: True}
            after = {r["arm"]: r["state"] for r in picture.rows()}
    assert all(not gone for gone in samples), [s for s in samples if s][:3]
    assert {a: before[a] for a in arms} == {a: after[a] for a in arms}
    arm_lines = [line for line in printed(out) if "arm" in line]
    assert not [line for line in arm_lines if line["alive"] is False]


# -- secured links ----------------------------------------------------------------------------


def make_certificates(folder: Path) -> dict[str, Path]:
    """A CA and a server certificate for 127.0.0.1 signed by it, as PEM files."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    valid = (now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=1))

    def name(common: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common)])

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name("malc test CA")).issuer_name(
        name("malc test CA")).public_key(ca_key.public_key()).serial_number(
        x509.random_serial_number()).not_valid_before(valid[0]).not_valid_after(valid[1])
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP256R1())
    server = (x509.CertificateBuilder().subject_name(name("127.0.0.1")).issuer_name(
        ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(valid[0]).not_valid_after(valid[1])
        .add_extension(x509.SubjectAlternativeName(
            [x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
        .sign(ca_key, hashes.SHA256()))
    paths = {name: folder / f"{name}.pem" for name in ("ca", "server", "server-key")}
    paths["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths["server"].write_bytes(server.public_bytes(serialization.Encoding.PEM))
    paths["server-key"].write_bytes(key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption()))
    return paths


def test_a_daemon_a_router_and_the_monitor_on_tls_with_passwords(tmp_path):
    certs = make_certificates(tmp_path)
    (tmp_path / "users.txt").write_text("arm7:arm-secret\nmonitor:monitor-secret\n")
    router_file = tmp_path / "router.json5"
    router_file.write_text(json.dumps({"transport": {
        "link": {"tls": {"listen_certificate": str(certs["server"]),
                         "listen_private_key": str(certs["server-key"])}},
        "auth": {"usrpwd": {"dictionary_file": str(tmp_path / "users.txt")}}}}))

    def client_file(name: str, user: str, password: str) -> Path:
        path = tmp_path / name
        path.write_text("// a client of the cell's TLS router\n" + json.dumps({"transport": {
            "link": {"tls": {"root_ca_certificate": str(certs["ca"])}},
            "auth": {"usrpwd": {"user": user, "password": password}}}}))
        return path

    arm_file = client_file("arm.json5", "arm7", "arm-secret")
    monitor_file = client_file("monitor.json5", "monitor", "monitor-secret")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    with router(endpoint, zenoh_config=str(router_file)), processes() as started:
        started.append(start_light("arm7", [endpoint], str(arm_file)))
        seen = run_malc("monitor", "--once", "--json", "--connect", endpoint,
                        "--zenoh-config", str(monitor_file), "--timeout", "5", timeout=60)
        assert seen.returncode == 0, seen.stderr
        (row,) = [json.loads(line) for line in seen.stdout.splitlines()]
        assert row["arm"] == "arm7" and row["alive"] is True and row["state"] == "learning"

        # Without the CA the TLS handshake fails; without the password the router refuses.
        refused = run_malc("monitor", "--once", "--connect", endpoint, "--timeout", "2",
                           timeout=60)
        assert refused.returncode == 1 and "no arm answered on tls/127.0.0.1:" in refused.stderr
        for name, user, password in (("no-ca.json5", "arm7", "arm-secret"),
                                     ("wrong.json5", "arm7", "guess")):
            path = client_file(name, user, password)
            if name == "no-ca.json5":
                document = json.loads(path.read_text().split("\n", 1)[1])
                del document["transport"]["link"]
                path.write_text(json.dumps(document))
            from runtime.config import StatusConfig
            from runtime.status.publisher import StatusPublisher

            with pytest.raises(BadInput, match="no router answered") as raised:
                StatusPublisher(StatusConfig(listen=[], connect=[endpoint],
                                             zenoh_config=str(path)), "intruder")
            assert "\n" not in str(raised.value)
        # Plain TCP to the TLS port is no way in either.
        plain = f"tcp/127.0.0.1:{endpoint.rsplit(':', 1)[1]}"
        with pytest.raises(zenoh.ZError):
            plain_client([plain]).close()


# -- the router itself ------------------------------------------------------------------------


def test_the_router_is_loopback_with_a_read_only_admin_space_and_health_to_read():
    config = router_config(["tcp/127.0.0.1:7447"], [])
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("scouting/gossip/enabled")) is False
    assert json.loads(config.get_json("adminspace/permissions")) == {"read": True,
                                                                     "write": False}
    endpoint = loopback(free_port())
    with Router([endpoint]) as served:
        client = plain_client([endpoint])
        try:
            (reply,) = list(client.get(f"@/{served.zid}/router", timeout=2.0))
            health = json.loads(reply.ok.payload.to_bytes())
        finally:
            client.close()
        assert health["locators"] == [endpoint]
        assert [s["whatami"] for s in health["sessions"]] == ["client"]
        assert served.health()["locators"] == [endpoint]


@pytest.mark.parametrize("args", [["--listen", "127.0.0.1:7447"], ["--lease-ms", "5"],
                                  ["--zenoh-config", "/no/such/file.json5"]])
def test_router_bad_input_is_one_line_and_exit_2(args):
    result = run_malc("router", *args, timeout=60)
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr


def test_a_taken_router_port_is_one_line_and_exit_2():
    endpoint = loopback(free_port())
    with router(endpoint):
        result = run_malc("router", "--listen", endpoint, timeout=60)
    assert result.returncode == 2 and "in use" in result.stderr
    assert result.stderr.count("\n") == 1


def test_a_daemon_whose_routers_are_down_exits_2_before_anything_moves(tmp_path):
    config = tmp_path / "client.toml"
    config.write_text(f'[status]\nlisten = []\nconnect = ["{loopback(free_port())}"]\n')
    result = run_malc("run", str(config), "--fast", "--logs", str(tmp_path / "logs"),
                      timeout=120)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "no router answered" in result.stderr
    assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())
