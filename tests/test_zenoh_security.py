"""Zenoh TLS, mutual TLS and access control with the service, through zenoh's own configuration.

The shipped example configs of docker/zenoh/ are used as they are, with only their certificate
directory and endpoint rewritten to a throw-away CA made here (``cryptography``) and a free loopback
port:

* router set-up (docker/compose.tls.yaml): a zenoh router session (router-tls.json5: TLS only,
  mutual TLS, access control by certificate name) in this process, ``hil serve`` as its client
  (hil-client-tls.json5, certificate ``hil-serve``) in a subprocess, watchers here
  (hil-watch-tls.json5).  A watcher with the ``hil-watch`` certificate receives every state; one
  without a certificate, or with one of another CA, cannot connect; one whose certificate is valid
  but whose name the access control does not know receives nothing on ``hil/**``; a watcher cannot
  publish on ``hil/**``; and ``hil serve`` listens on no TCP port at all.
* peer set-up (hil-serve-tls.json5): ``hil serve`` itself listens on TLS only; a watcher that trusts
  the CA (hil-peer-watch-tls.json5) receives every state, one that does not, or that speaks plain
  TCP, never connects; the service's only listening TCP port is the TLS one.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import (
    FAST,
    PY,
    Bus,
    Procs,
    free_port,
    make_recording,
    play,
    start_serve,
    wait_exit,
    wait_for,
)

from hil.errors import TransportError
from hil.io.mcap_sink import read_mcap

#: Processes and networks end to end: not in ``pytest -m "not slow"`` (docs/guide/testing.md).
pytestmark = pytest.mark.slow

x509 = pytest.importorskip("cryptography.x509")
import zenoh  # noqa: E402
from cryptography.hazmat.primitives import hashes, serialization  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID  # noqa: E402

from hil.io.zenoh_io import ZenohWatcher, zenoh_config  # noqa: E402

ZENOH_DIR = Path(__file__).resolve().parents[1] / "docker" / "zenoh"
SC = "zenoh-tls-600km"
#: 0.3 h at 12 s: 91 samples.
SCENARIO = f"""
name = "{SC}"
epoch = "2000-01-01T12:00:00Z"
duration_h = 0.3
sample_interval_s = 12.0
[orbit]
perigee_altitude_km = 600.0
inclination_deg = 98.3
"""
N_SAMPLES = 91
#: Bounded waits [s].
STATES_TIMEOUT_S = 60.0


# ------------------------------------------------------------------------------ certificates


def _name(cn: str) -> Any:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _key() -> Any:
    return ec.generate_private_key(ec.SECP256R1())


def _write(d: Path, stem: str, key: Any, cert: Any) -> None:
    pem = serialization.Encoding.PEM
    (d / f"{stem}.key").write_bytes(key.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                                                      serialization.NoEncryption()))
    (d / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _ca(cn: str) -> tuple[Any, Any]:
    key = _key()
    now = dt.datetime.now(dt.UTC)
    usage = x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                          data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                          encipher_only=False, decipher_only=False)
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(_name(cn))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(usage, critical=True)
            .sign(key, hashes.SHA256()))
    return key, cert


def _leaf(ca: tuple[Any, Any], cn: str, *, server: bool) -> tuple[Any, Any]:
    ca_key, ca_cert = ca
    key = _key()
    now = dt.datetime.now(dt.UTC)
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    b = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_cert.subject)
         .public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=1))
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.ExtendedKeyUsage([usage]), critical=False))
    if server:
        b = b.add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
                                                         x509.DNSName("localhost")]), critical=False)
    return key, b.sign(ca_key, hashes.SHA256())


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The file names docker/zenoh/make-certs.sh writes, plus an unknown name and another CA's."""
    d = tmp_path_factory.mktemp("certs")
    ca = _ca("test CA")
    _write(d, "ca", *ca)
    _write(d, "server", *_leaf(ca, "zenoh-router", server=True))
    for cn in ("hil-serve", "hil-watch", "hil-intruder"):
        _write(d, cn, *_leaf(ca, cn, server=False))
    _write(d, "rogue-watch", *_leaf(_ca("another CA"), "hil-watch", server=False))
    return d


def example_config(name: str, out: Path, certs: Path, port: int, *, cert: str | None = None,
                   drop: tuple[str, ...] = ()) -> Path:
    """docker/zenoh/<name> with its certificate directory and endpoint moved to ``certs`` and loopback
    ``port``; ``cert`` swaps the client certificate's stem, ``drop`` removes the lines with those keys."""
    text = (ZENOH_DIR / name).read_text()
    n = 0
    for old in ("/etc/zenoh/certs/", "/etc/hil/certs/", "docker/zenoh/certs/"):
        n += text.count(old)
        text = text.replace(old, f"{certs}/")
    for old in ("tls/zenoh-router:7447", "tls/0.0.0.0:7447", "tls/127.0.0.1:7447"):
        n += text.count(old)
        text = text.replace(old, f"tls/127.0.0.1:{port}")
    assert n >= 2 and '"/etc/' not in text and ':7447"' not in text, text  # the rewrite found what it moves
    if cert is not None:
        for stem in ("hil-serve", "hil-watch"):
            text = text.replace(f"/{stem}.", f"/{cert}.")
    lines = text.splitlines(keepends=True)
    kept = [ln for ln in lines if not any(ln.strip().startswith(k + ":") for k in drop)]
    assert len(lines) - len(kept) == len(drop)
    path = out / f"{name}.{port}.{cert or 'default'}.{'-'.join(drop) or 'all'}.json5"
    path.write_text("".join(kept))
    return path


def listening_tcp_ports(pid: int) -> set[int]:
    """TCP ports a process has a listening socket on (its socket inodes matched in /proc/net/tcp[6])."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # state 0A = LISTEN
                ports.add(int(f[1].rsplit(":", 1)[1], 16))
    return ports


class Collect:
    """What one watcher got (zenoh calls back on its own threads)."""

    def __init__(self) -> None:
        self.states: list[dict[str, Any]] = []
        self.lock = threading.Lock()

    def __call__(self, rec: dict[str, Any]) -> None:
        with self.lock:
            self.states.append(rec)

    def n(self) -> int:
        with self.lock:
            return len(self.states)


def _watch(path: Path, on_state: Collect | None = None) -> ZenohWatcher:
    return ZenohWatcher(zenoh_config(config_file=path, role="watch"), SC, on_state=on_state)


def _serve_cmd(rec: Path, bus: Bus, d: Path, cfg: Path) -> list[str]:
    return [PY, "-m", "hil.cli", "serve", "--can-config", str(bus.ini(d / "can.ini")), "--scenario",
            str(rec / "scenario.toml"), "--mcap", str(d / "run.mcap"), "--rrd", str(d / "run.rrd"),
            "--zenoh-config", str(cfg), "--idle-exit", "2"]


@pytest.fixture(scope="module")
def rec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_recording(tmp_path_factory.mktemp("tls-rec"), SCENARIO)


# ------------------------------------------------------------------------------ router, mTLS, ACL


@pytest.fixture(scope="module")
def routed(rec: Path, certs: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    d = tmp_path_factory.mktemp("routed")
    port = free_port()
    router = zenoh.open(zenoh.Config.from_file(str(example_config("router-tls.json5", d, certs, port))))
    pr = Procs(d)
    watchers: list[ZenohWatcher] = []
    try:
        bus = Bus.private()
        client_cfg = example_config("hil-client-tls.json5", d, certs, port)
        serve = start_serve(pr, "serve", _serve_cmd(rec, bus, d, client_cfg))
        listening = listening_tcp_ports(serve.pid)
        good, intruder = Collect(), Collect()
        w_good = _watch(example_config("hil-watch-tls.json5", d, certs, port), good)
        watchers.append(w_good)
        intruder_cfg = example_config("hil-watch-tls.json5", d, certs, port, cert="hil-intruder")
        w_intruder = _watch(intruder_cfg, intruder)
        watchers.append(w_intruder)
        # another session with a watcher's certificate tries to publish a fake state
        forger = _watch(example_config("hil-watch-tls.json5", d, certs, port))
        watchers.append(forger)
        assert w_good.wait_alive(30.0, SC)
        time.sleep(0.5)  # let the subscriptions' declarations reach the router and the service
        forger.session.put(f"hil/{SC}/state", b'{"forged": true}')
        play(rec / "frames.log", bus, FAST)
        wait_for(lambda: good.n() >= N_SAMPLES, STATES_TIMEOUT_S, "every state at the hil-watch watcher")
        latest_good = w_good.get_latest("state")
        latest_intruder = w_intruder.get_latest("state")
        intruder_alive = set(w_intruder.alive)
        assert wait_exit(serve) == 0, pr.text("serve")
        yield {"dir": d, "port": port, "good": good, "intruder": intruder, "listening": listening,
               "latest_good": latest_good, "latest_intruder": latest_intruder,
               "intruder_alive": intruder_alive, "mcap": d / "run.mcap"}
    finally:
        for w in watchers:
            w.close()
        pr.close()
        router.close()


def test_a_client_with_the_right_certificate_receives_every_state(routed: dict[str, Any]) -> None:
    got = routed["good"].states
    recorded = read_mcap(routed["mcap"]).topics["/estimate/state"]
    assert len(recorded) == N_SAMPLES
    assert [s["time_utc"] for s in got] == [s["time_utc"] for s in recorded]  # all of them, in order
    assert [s["pub"]["seq"] for s in got] == list(range(N_SAMPLES))
    assert all("forged" not in s for s in got)  # a watcher's certificate cannot publish on hil/**
    assert routed["latest_good"] is not None and routed["latest_good"]["pub"]["spacecraft"] == SC


def test_an_acl_rule_denies_a_subscriber_on_hil(routed: dict[str, Any]) -> None:
    # the intruder's certificate is signed by the same CA: it connects, but the ACL knows no such name
    assert routed["intruder"].states == []
    assert routed["latest_intruder"] is None and routed["intruder_alive"] == set()


@pytest.mark.parametrize("how", ["no certificate", "another CA", "plain tcp"])
def test_a_client_without_the_certificate_cannot_connect(routed: dict[str, Any], certs: Path,
                                                         how: str) -> None:
    d, port = routed["dir"], routed["port"]  # the router is still up (module fixture)
    if how == "no certificate":
        cfg = zenoh_config(config_file=example_config(
            "hil-watch-tls.json5", d, certs, port,
            drop=("enable_mtls", "connect_certificate", "connect_private_key")), role="watch")
    elif how == "another CA":
        rogue = example_config("hil-watch-tls.json5", d, certs, port, cert="rogue-watch")
        cfg = zenoh_config(config_file=rogue, role="watch")
    else:
        cfg = zenoh_config(connect=[f"tcp/127.0.0.1:{port}"], role="watch")
        cfg.insert_json5("mode", '"client"')  # a client fails at open when it reaches no router
    with pytest.raises(TransportError, match="Unable to connect"):
        ZenohWatcher(cfg, SC).close()
    # while the right certificate still gets in
    _watch(example_config("hil-watch-tls.json5", d, certs, port)).close()


def test_the_service_listens_on_no_plain_tcp_port(routed: dict[str, Any]) -> None:
    # hil-client-tls.json5 connects over TLS and lists no listen endpoint: no plain-TCP default
    assert routed["listening"] == set()


# ------------------------------------------------------------------------------ peer, TLS only


def test_peer_tls_only_service(rec: Path, certs: Path, tmp_path: Path, procs_: Procs) -> None:
    port = free_port()
    bus = Bus.private()
    serve_cfg = example_config("hil-serve-tls.json5", tmp_path, certs, port)
    serve = start_serve(procs_, "serve", _serve_cmd(rec, bus, tmp_path, serve_cfg))
    assert listening_tcp_ports(serve.pid) == {port}  # the TLS endpoint and nothing else
    good, untrusting, plain = Collect(), Collect(), Collect()
    ws = [_watch(example_config("hil-peer-watch-tls.json5", tmp_path, certs, port), good)]
    try:
        # trusts only the system's CAs, not ours: the handshake fails
        ws.append(_watch(example_config("hil-peer-watch-tls.json5", tmp_path, certs, port,
                                        drop=("root_ca_certificate",)), untrusting))
        plain_cfg = zenoh_config(connect=[f"tcp/127.0.0.1:{port}"], role="watch")
        ws.append(ZenohWatcher(plain_cfg, SC, on_state=plain))
        assert ws[0].wait_alive(30.0, SC)
        time.sleep(0.5)
        play(rec / "frames.log", bus, FAST)
        wait_for(lambda: good.n() >= N_SAMPLES, STATES_TIMEOUT_S, "every state at the trusting watcher")
        assert wait_exit(serve) == 0, procs_.text("serve")
        assert [s["pub"]["seq"] for s in good.states] == list(range(N_SAMPLES))
        for w, got in ((ws[1], untrusting), (ws[2], plain)):
            assert got.states == [] and w.alive == set()
            assert list(w.session.info.peers_zid()) == []  # never connected
    finally:
        for w in ws:
            w.close()


@pytest.fixture
def procs_(tmp_path: Path) -> Iterator[Procs]:
    pr = Procs(tmp_path)
    try:
        yield pr
    finally:
        pr.close()
