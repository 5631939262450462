"""Mutual TLS and access control by certificate CN, with the shipped example configurations.

Throwaway certificates are made with the ``openssl`` command line in a temporary folder: a CA,
the station's certificate, an operator (CN ``operator``), an observer (CN ``observer``), a
certificate of the right CA with a CN the station does not list (``intruder``) and one from
another CA with the CN ``operator``. The configs in ``configs/zenoh_mtls_*.json5`` are used as
shipped, with their ``certs/`` paths pointed at the temporary folder and a free port.
"""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from teleop_vf.link.client import OperatorLink
from teleop_vf.link.protocol import Keys
from teleop_vf.link.session import SessionOptions, free_port, open_session
from teleop_vf.link.station_link import StationLink

ROOT = Path(__file__).resolve().parents[1]
STATION_CONFIG = ROOT / "configs" / "zenoh_mtls_station.json5"
OPERATOR_CONFIG = ROOT / "configs" / "zenoh_mtls_operator.json5"

pytestmark = [
    pytest.mark.zenoh,
    pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command"),
]

LEAF_EXT = """\
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=DNS:localhost,IP:127.0.0.1
"""

STATE = {
    "t": 0.0,
    "seq_applied": None,
    "tool_position": [0.6, 0.0, 0.2],
    "tool_velocity": [0.0, 0.0, 0.0],
    "contact": False,
    "normal_force": 0.0,
    "force_setpoint": 5.0,
    "speed_setpoint": 0.02,
    "region": "free",
    "guidance": [0.0, 0.0, 0.0],
    "hold": True,
    "hold_reason": "no_command",
}


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def _ca(name: str, cwd: Path) -> None:
    _openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-days", "2", "-keyout", f"{name}.key", "-out", f"{name}.pem", "-subj", f"/CN={name}",
        "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign",
        cwd=cwd,
    )  # fmt: skip


def _leaf(name: str, cn: str, ca: str, cwd: Path) -> None:
    _openssl(
        "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}",
        cwd=cwd,
    )  # fmt: skip
    _openssl(
        "x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
        "-CAcreateserial", "-days", "2", "-out", f"{name}.pem", "-extfile", "leaf.ext",
        cwd=cwd,
    )  # fmt: skip


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("certs")
    (folder / "leaf.ext").write_text(LEAF_EXT)
    _ca("ca", folder)
    _ca("otherca", folder)
    _leaf("station", "station", "ca", folder)
    _leaf("operator", "operator", "ca", folder)
    _leaf("observer", "observer", "ca", folder)
    _leaf("intruder", "intruder", "ca", folder)
    _leaf("rogue", "operator", "otherca", folder)
    return folder


def _config(template: Path, certs: Path, out: Path, cert: str = "operator", ca: str = "ca") -> Path:
    """The shipped config with its cert paths in ``certs`` (and another key pair or CA)."""
    text = template.read_text()
    text = text.replace('"certs/operator.', f'"certs/{cert}.').replace(
        '"certs/ca.', f'"certs/{ca}.'
    )
    out.write_text(text.replace('"certs/', f'"{certs}/'))
    return out


def _wait(check: Any, timeout: float) -> Any:
    deadline = time.monotonic() + timeout
    while not (result := check()) and time.monotonic() < deadline:
        time.sleep(0.002)
    return result


@contextmanager
def mtls_station(certs: Path, tmp_path: Path) -> Iterator[tuple[StationLink, int]]:
    port = free_port()
    config = _config(STATION_CONFIG, certs, tmp_path / "station.json5")
    options = SessionOptions(config_file=config, listen=(f"tls/127.0.0.1:{port}",))
    with open_session(options) as session:
        with StationLink(session, Keys(), config={"secure": True}) as station:
            station.session = session  # type: ignore[attr-defined]  # for the link checks
            yield station, port


def _peer_cns(station: StationLink) -> list[str]:
    """The certificate common names of the station's links."""
    links = station.session.info.links()  # type: ignore[attr-defined]
    return sorted(str(link.auth_identifier) for link in links)


@contextmanager
def polling(station: StationLink) -> Iterator[None]:
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            station.poll(time.monotonic())
            time.sleep(0.001)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=5.0)


@contextmanager
def mtls_operator(
    certs: Path, tmp_path: Path, port: int, cert: str, ca: str = "ca"
) -> Iterator[OperatorLink]:
    config = _config(OPERATOR_CONFIG, certs, tmp_path / f"{cert}-{ca}.json5", cert, ca)
    options = SessionOptions(config_file=config, connect=(f"tls/localhost:{port}",))
    with open_session(options) as session, OperatorLink(session, Keys(), cert) as op:
        yield op


def _poll_for(station: StationLink, seconds: float, op: OperatorLink | None = None) -> list:
    """Poll (and let ``op`` send) for ``seconds``; the commands the station returned."""
    got = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if op is not None:
            op.send((0.01, 0.0, 0.0))
        cmd, _ = station.poll(time.monotonic())
        if cmd is not None:
            got.append(cmd)
        time.sleep(0.01)
    return got


def test_shipped_configs_load(certs: Path, tmp_path: Path) -> None:
    from teleop_vf.link.session import make_config

    for template in (STATION_CONFIG, OPERATOR_CONFIG):
        conf = make_config(
            SessionOptions(config_file=_config(template, certs, tmp_path / template.name))
        )
        assert "tls" in conf.get_json("transport/link/protocols")


def test_operator_with_a_valid_certificate_commands_the_station(
    certs: Path, tmp_path: Path
) -> None:
    with mtls_station(certs, tmp_path) as (station, port):
        with mtls_operator(certs, tmp_path, port, "operator") as op:
            with polling(station):
                assert op.wait_for_station(3.0)  # its token, and its cmd subscriber known here
            sent = op.send((0.02, 0.0, 0.0), assist=0.5)
            cmd = _wait(lambda: station.poll(time.monotonic())[0], 2.0)
            assert cmd == sent and cmd.operator == "operator"
            assert _peer_cns(station) == ["operator"]
            assert "operator" in station.stats()["operators_alive"]
            station.publish_state(STATE)  # the station's own output reaches the operator
            assert _wait(op.latest_state, 2.0)["region"] == "free"


@pytest.mark.parametrize(
    ("cert", "ca"),
    [
        ("rogue", "ca"),  # CN operator, signed by another CA: the station refuses the handshake
        ("rogue", "otherca"),  # … and it trusts another CA: it refuses the station too
    ],
)
def test_certificate_from_another_ca_cannot_connect(
    certs: Path, tmp_path: Path, cert: str, ca: str
) -> None:
    with mtls_station(certs, tmp_path) as (station, port):
        with mtls_operator(certs, tmp_path, port, cert, ca) as op:
            assert not op.station_alive(0.3)
            assert _poll_for(station, 0.4, op) == []
            assert _peer_cns(station) == []  # no link at all
        assert station.stats()["received"]["cmd"] == 0
        assert station.stats()["operators_alive"] == []


def test_valid_ca_but_observer_cn_cannot_command(certs: Path, tmp_path: Path) -> None:
    with mtls_station(certs, tmp_path) as (station, port):
        with mtls_operator(certs, tmp_path, port, "observer") as observer:
            # Connected and allowed to observe: token, queries and state go through …
            assert _wait(lambda: station.poll(time.monotonic()) and observer.station_alive(0.2), 3)
            assert _wait(lambda: station.poll(time.monotonic()) and _alive(station, "observer"), 2)
            station.publish_state(STATE)
            assert _wait(observer.latest_state, 2.0) is not None
            # … but its commands are denied by the station's access control.
            assert _poll_for(station, 0.5, observer) == []
            assert station.stats()["received"]["cmd"] == 0
            assert observer.seq > 10
            with polling(station):
                assert observer.query_config() == {"secure": True}
            assert _peer_cns(station) == ["observer"]


def test_valid_ca_but_unlisted_cn_gets_nothing(certs: Path, tmp_path: Path) -> None:
    with mtls_station(certs, tmp_path) as (station, port):
        with mtls_operator(certs, tmp_path, port, "intruder") as intruder:
            # The TLS link is up (right CA), so what follows is the access control's doing.
            assert _wait(lambda: _peer_cns(station) == ["intruder"], 2.0)
            assert _poll_for(station, 0.5, intruder) == []
            station.publish_state(STATE)
            time.sleep(0.2)
            assert intruder.latest_state() is None
            assert not intruder.station_alive(0.2)
        stats = station.stats()
        assert stats["received"]["cmd"] == 0 and stats["operators_alive"] == []


def _alive(station: StationLink, name: str) -> bool:
    return name in station.stats()["operators_alive"]
