"""Zenoh adapter: publish the estimator's state, residuals and health; watch them from elsewhere.

Key expressions and payloads: :mod:`hil.io.zenoh_keys` (re-exported here).

**One priority for every kind.**  Zenoh keeps the order of puts only within a priority: a health
record on a lower priority than the states reached a subscriber after later states (measured: with
DATA_LOW, 277 of 300 health records arrived behind states recorded after them), so its
``samples_processed`` looked behind the states already seen.  All kinds use priority DATA, so a
subscriber sees every record in the order the pipeline emitted it (tests/test_zenoh_io.py).

**Why DROP everywhere.** A zenoh publisher with congestion control BLOCK waits when a peer's
transmission queue is full, i.e. a slow or stalled subscriber would stall ``on_state`` and with it
the estimator.  A bench user needs the opposite: the filter keeps estimating and recording (the
MCAP is the record of truth, docs/guide/service.md: a zenoh peer gone, the service keeps estimating and
recording), and a slow watcher may lose samples, which it sees as ``seq`` gaps and can recover
with a query on ``.../latest``.  The links are reliable (TCP), so on a healthy loopback link
nothing is lost at the service's rates (at most 1,600 samples/s from a saturated CAN bus; a burst
of thousands of puts back to back can outrun the link and be dropped).  Batching stays on
(``express=False``): zenoh flushes a batch as soon as its transmit task runs, so the latency is
the same as with ``express=True`` (measured: median about 0.3 ms between processes either way),
but with ``express=True`` every put needs a queue slot of its own, and on a CPU-starved machine
(two busy processes on two cores) DROP then lost a few states in 2,000 within zenoh's 1 ms
``wait_before_drop``; batched, none were lost.

**Never raising into the pipeline.** Publishing with no peer present costs one routing lookup; a
peer that disappears is dropped by zenoh; any exception from encoding or from zenoh (for
instance after the session was closed) is caught, counted in :attr:`ZenohSink.n_errors` and
logged once per kind.

**Configuration** (:func:`zenoh_config`), resolved in this order: explicit ``listen``/``connect``
endpoints (flags) → the zenoh config file (JSON5 or YAML: endpoints, TLS under
``transport/link/tls``, ``access_control``, ``transport/auth/usrpwd``...) → the embedded default
peer mode, multicast scouting off, listening on ``tcp/127.0.0.1:7447`` (docs/guide/zenoh.md).  A default is
applied only where the file leaves the key unset, and a file that asks for TLS never gets the
plain-TCP listen default (docs/zenoh-security.md: TLS, mutual TLS, access control).

Example (two sessions in one process)::

    >>> cfg = zenoh_config(listen=["tcp/127.0.0.1:17447"])
    >>> sink = ZenohSink(cfg, "demo")
    >>> got = []
    >>> w = ZenohWatcher(zenoh_config(connect=["tcp/127.0.0.1:17447"], role="watch"), "demo",
    ...                  on_state=got.append)
    >>> sink.on_state({"t_unix_utc_s": 0.0}); w.get_latest()["pub"]["seq"]
    0
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import queue
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from hil.errors import ConfigError, TransportError
from hil.io.zenoh_keys import (
    ENCODING,
    KEY_PREFIX,
    KINDS,
    PAYLOAD_SCHEMA,
    alive_key,
    check_spacecraft,
    decode_payload,
    encode_record,
    key_for,
    latest_key,
    payload_schema,
    record_to_dict,
    spacecraft_of_key,
)
from hil.pipeline import Sink

__all__ = [
    "DEFAULT_ENDPOINT", "DEFAULT_LISTEN", "DEFAULT_CONNECT_WATCH", "KINDS", "PAYLOAD_SCHEMA", "ENCODING",
    "ZenohSink", "ZenohWatcher", "zenoh_config", "open_session", "key_for", "latest_key", "alive_key",
    "check_spacecraft", "spacecraft_of_key", "encode_record", "decode_payload",
    "record_to_dict", "payload_schema", "asks_for_tls", "config_from_args",
]

log = logging.getLogger(__name__)

#: The service's embedded listen endpoint (docs/guide/zenoh.md) and what watchers connect to by default.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_LISTEN: tuple[str, ...] = (DEFAULT_ENDPOINT,)
#: Watchers (``hil watch``) listen nowhere and connect to the service's default endpoint.
DEFAULT_CONNECT_WATCH: tuple[str, ...] = (DEFAULT_ENDPOINT,)


# ------------------------------------------------------------------ configuration

_ZERR_UNKNOWN = re.compile(r"unknown (?:field|variant) `([^`]+)`")
_ZERR_LOCATION = re.compile(r"line: (\d+), column: (\d+)")


def _zerror_text(exc: BaseException) -> str:
    """A zenoh error message without its trailing Rust source location."""
    return re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(exc)).strip()


def _set(cfg: zenoh.Config, key: str, value: Any, what: str) -> None:
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh {what} {value!r}: {_zerror_text(exc)}", key=key) from exc


def _load_file(path: str | Path) -> zenoh.Config:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"zenoh config file {str(p)!r} does not exist", key="zenoh_config")
    try:
        return zenoh.Config.from_file(str(p))
    except zenoh.ZError as exc:
        text = _zerror_text(exc)
        m = _ZERR_UNKNOWN.search(text)
        loc = _ZERR_LOCATION.search(text)
        where = f" (line {loc.group(1)}, column {loc.group(2)})" if loc else ""
        if m:
            allowed = re.search(r"expected one of (.*?)\"", text)
            hint = f"; allowed here: {allowed.group(1)}" if allowed else ""
            raise ConfigError(f"zenoh config file {str(p)!r}: unknown key or value {m.group(1)!r}"
                              f"{where}{hint}", key=m.group(1)) from exc
        raise ConfigError(f"zenoh config file {str(p)!r}: {text}", key="zenoh_config") from exc


def _endpoints(value: str | Iterable[str], what: str) -> list[str]:
    eps = [value] if isinstance(value, str) else list(value)
    for e in eps:
        if not isinstance(e, str) or "/" not in e:
            raise ConfigError(f"zenoh {what} endpoint {e!r} must look like <protocol>/<address>, "
                              "e.g. tcp/127.0.0.1:7447", key=f"{what}/endpoints")
    return eps


def zenoh_config(listen: str | Sequence[str] | None = None, connect: str | Sequence[str] | None = None,
                 config_file: str | Path | None = None, *, role: str = "serve") -> zenoh.Config:
    """The zenoh session configuration, resolved flags → config file → embedded default.

    Parameters
    ----------
    listen, connect : endpoint or list of endpoints, optional
        ``<protocol>/<address>`` (``tcp/127.0.0.1:7447``, ``tls/host:7447``...); they replace
        ``listen/endpoints`` / ``connect/endpoints`` of the file and of the default.
        ``listen=[]`` listens nowhere.
    config_file : path, optional
        A zenoh config file (JSON5, JSON or YAML, as ``zenoh.Config.from_file`` reads it).
        Unknown keys → :class:`ConfigError` naming the file, the key and the line.
    role : ``"serve"`` | ``"watch"``
        The embedded default: both are peers with multicast scouting off; ``serve`` listens on
        ``tcp/127.0.0.1:7447`` (:data:`DEFAULT_LISTEN`), ``watch`` listens nowhere and connects
        there (:data:`DEFAULT_CONNECT_WATCH`).

    Notes
    -----
    A default is applied only where the file leaves a key unset (zenoh reports unset ``mode``
    and ``scouting/multicast/enabled`` as ``null`` and unset listen endpoints as its per-mode
    default map), so a file that only adds access control keeps the loopback peer set-up.  A file
    that asks for TLS (:func:`asks_for_tls`: a ``tls/`` or ``quic/`` endpoint, or certificates
    under ``transport/link/tls``) never gets the plain-TCP default listen endpoint: without its own
    ``listen`` it listens nowhere.
    """
    if role not in ("serve", "watch"):
        raise ValueError(f"role must be 'serve' or 'watch', got {role!r}")
    cfg = _load_file(config_file) if config_file is not None else zenoh.Config()
    pristine = zenoh.Config()

    def unset(key: str) -> bool:
        return bool(cfg.get_json(key) == pristine.get_json(key))

    if unset("mode"):
        _set(cfg, "mode", "peer", "mode")
    if unset("scouting/multicast/enabled"):
        _set(cfg, "scouting/multicast/enabled", False, "multicast scouting")
    if listen is not None:
        _set(cfg, "listen/endpoints", _endpoints(listen, "listen"), "listen endpoints")
    elif unset("listen/endpoints"):
        plain = role == "serve" and not asks_for_tls(cfg)
        _set(cfg, "listen/endpoints", list(DEFAULT_LISTEN) if plain else [], "listen endpoints")
    if connect is not None:
        _set(cfg, "connect/endpoints", _endpoints(connect, "connect"), "connect endpoints")
    elif role == "watch" and unset("connect/endpoints"):
        _set(cfg, "connect/endpoints", list(DEFAULT_CONNECT_WATCH), "connect endpoints")
    return cfg


#: Keys under ``transport/link/tls`` that configure certificates (zenoh's own names; ``*_base64`` too).
_TLS_FILE_KEYS = ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate",
                  "connect_private_key")
_SECURE_PROTOCOLS = ("tls/", "quic/")


def _flat_endpoints(value: Any) -> list[str]:
    """Endpoints of a ``listen/endpoints`` or ``connect/endpoints`` value: a list, or a per-mode map."""
    if isinstance(value, str):
        return [value]
    if isinstance(value, Mapping):
        return [e for v in value.values() for e in _flat_endpoints(v)]
    if isinstance(value, list):
        return [e for v in value for e in _flat_endpoints(v)]
    return []


def asks_for_tls(cfg: zenoh.Config) -> bool:
    """Whether a zenoh config uses TLS: a ``tls/`` or ``quic/`` endpoint to listen on or connect to, or
    a certificate or key under ``transport/link/tls``."""
    for key in ("listen/endpoints", "connect/endpoints"):
        try:
            eps = _flat_endpoints(json.loads(cfg.get_json(key)))
        except (zenoh.ZError, ValueError):
            continue
        if any(e.startswith(_SECURE_PROTOCOLS) for e in eps):
            return True
    try:
        tls = json.loads(cfg.get_json("transport/link/tls"))
    except (zenoh.ZError, ValueError):
        return False
    return isinstance(tls, dict) and any(tls.get(k) or tls.get(k + "_base64") for k in _TLS_FILE_KEYS)


def _endpoints_of(cfg: zenoh.Config, key: str) -> str:
    try:
        return str(cfg.get_json(key))
    except zenoh.ZError:
        return "?"


def open_session(config: zenoh.Config) -> zenoh.Session:
    """``zenoh.open(config)``; failures become :class:`ConfigError` (bad endpoint syntax or protocol)
    or :class:`TransportError` (e.g. the listen port is taken by another estimator)."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        text = _zerror_text(exc)
        listen = _endpoints_of(config, "listen/endpoints")
        if "Address already in use" in text or "bound to" in text:
            raise TransportError(f"cannot listen on {listen}: {text}. Is another estimator running? "
                                 "Pick another endpoint with --zenoh-listen") from exc
        if "not supported" in text or "invalid" in text.lower() or "must be of the form" in text:
            raise ConfigError(f"zenoh endpoints (listen {listen}, connect "
                              f"{_endpoints_of(config, 'connect/endpoints')}): {text}",
                              key="listen/endpoints") from exc
        raise TransportError(f"cannot open a zenoh session: {text}") from exc


def config_from_args(args: argparse.Namespace, *, role: str = "serve") -> zenoh.Config:
    """:func:`zenoh_config` from the zenoh flags of ``hil serve`` (``zenoh_listen``, ``zenoh_connect``,
    ``zenoh_config``: lists of endpoints, ``none`` for none, and a config file)."""
    def eps(v: list[str] | None) -> list[str] | None:
        if v is None:
            return None
        return [] if v == ["none"] else [e for e in v if e != "none"]

    return zenoh_config(eps(getattr(args, "zenoh_listen", None)), eps(getattr(args, "zenoh_connect", None)),
                        getattr(args, "zenoh_config", None), role=role)


# ------------------------------------------------------------------ publisher side

#: Records waiting for a background publisher at most (:class:`ZenohSink`, ``background``) [records]:
#: 2.5 s of states and residuals at 1,600 samples/s (a saturated 1 Mbit/s bus), ≤ about 80 MB.
BACKGROUND_MAX = 8192
#: How long :meth:`ZenohSink.close` waits for a background publisher to put what waits [s].
BACKGROUND_CLOSE_S = 30.0


class ZenohSink(Sink):
    """A pipeline sink publishing state, residual and health records over zenoh.

    Parameters
    ----------
    session_or_config : zenoh.Session | zenoh.Config | None
        An open session, or a config to open one with (``None``: :func:`zenoh_config` defaults).
    spacecraft : str
        The ``<sc>`` chunk of every key (validated by :func:`check_spacecraft`).
    close_session : bool
        Close the session in :meth:`close` (default True, also for a session passed in).
    express : bool
        zenoh ``express`` (no batching) for the publishers; off by default (module docstring).
    background : bool
        Encode and put on a publisher thread of the sink's own (``hil serve``), not on the caller's:
        a put of a state (about 26 kB) waits a few hundred µs for zenoh's transmit task, which then
        no longer holds up the event loop that reads the bus and steps the filter (zenoh releases
        the GIL while it waits).  The records go out in the order they came, one FIFO for every
        kind; ``seq`` is counted when a record comes, so a record dropped because
        ``background_max`` records already wait (:attr:`n_dropped`, as zenoh's own DROP would) is a
        ``seq`` gap at the subscribers.  :meth:`close` publishes what waits first.  Off by default:
        then each put is done when the hook returns.
    background_max : int
        Records waiting for the publisher thread at most [records] (default
        :data:`BACKGROUND_MAX`).

    Notes
    -----
    Sink methods (called by the pipeline, on its thread): :meth:`on_state`, :meth:`on_residual`,
    :meth:`on_health` publish; the other hooks are :class:`~hil.pipeline.Sink`'s no-ops (frames and
    samples go to MCAP only; rejects reach zenoh through residual and health records; the truth and
    estimate − truth are never published, they stay in MCAP/Rerun).  None of them raises.  The
    queryable answers from zenoh's threads; it reads the latest payload bytes, replaced atomically
    on each put.  Records are immutable (frozen, read-only arrays), so the publisher thread reads
    them as they are.
    """

    def __init__(self, session_or_config: zenoh.Session | zenoh.Config | None, spacecraft: str, *,
                 close_session: bool = True, express: bool = False, background: bool = False,
                 background_max: int = 0) -> None:
        self.spacecraft = check_spacecraft(spacecraft)
        if isinstance(session_or_config, zenoh.Session):
            self.session = session_or_config
        else:
            cfg = session_or_config if session_or_config is not None else zenoh_config()
            self.session = open_session(cfg)
        self._close_session = close_session
        self._closed = False
        self._lock = threading.Lock()
        self.n_published: dict[str, int] = dict.fromkeys(KINDS, 0)
        self.n_errors: dict[str, int] = dict.fromkeys(KINDS, 0)
        self.n_queries = 0
        self.last_error: str | None = None
        self._seq: dict[str, int] = dict.fromkeys(KINDS, 0)
        self.n_dropped: dict[str, int] = dict.fromkeys(KINDS, 0)
        self._background_max = int(background_max) if background_max > 0 else BACKGROUND_MAX
        self._queue: queue.SimpleQueue[tuple[str, Any, int] | None] | None = None
        self._n_queued = 0  # records given to the background publisher, and those it has put
        self._n_taken = 0
        self._thread: threading.Thread | None = None
        self._latest: dict[str, bytes] = {}
        self._latest_keys = {k: zenoh.KeyExpr(latest_key(self.spacecraft, k)) for k in KINDS}
        try:
            cc = zenoh.CongestionControl.DROP
            self._pubs = {
                k: self.session.declare_publisher(
                    key_for(self.spacecraft, k), encoding=zenoh.Encoding.APPLICATION_JSON,
                    congestion_control=cc, express=express,
                    priority=zenoh.Priority.DATA)
                for k in KINDS}
            self._queryable = self.session.declare_queryable(f"{KEY_PREFIX}/{self.spacecraft}/*/latest",
                                                             self._on_query)
            self._token = self.session.liveliness().declare_token(alive_key(self.spacecraft))
        except zenoh.ZError as exc:
            if close_session:
                self.session.close()
            raise TransportError(f"zenoh declarations for {self.spacecraft!r} failed: "
                                 f"{_zerror_text(exc)}") from exc
        if background:
            self._queue = queue.SimpleQueue()
            self._thread = threading.Thread(target=self._publisher, name=f"zenoh publisher {self.spacecraft}",
                                            daemon=True)
            self._thread.start()

    # -- pipeline sink protocol ---------------------------------------------------------------
    def on_state(self, record: Any) -> None:
        """Publish on ``hil/<sc>/state`` and keep it as the latest state."""
        self._publish("state", record)

    def on_residual(self, record: Any) -> None:
        """Publish on ``hil/<sc>/residual``."""
        self._publish("residual", record)

    def on_health(self, record: Any) -> None:
        """Publish on ``hil/<sc>/health``."""
        self._publish("health", record)

    def _publish(self, kind: str, record: Any) -> None:
        if self._closed:
            return
        seq = self._seq[kind]
        self._seq[kind] = seq + 1
        q = self._queue
        if q is None:
            self._put(kind, record, seq)
        elif q.qsize() >= self._background_max:
            self.n_dropped[kind] += 1
        else:
            self._n_queued += 1
            q.put((kind, record, seq))

    @property
    def idle(self) -> bool:
        """True when every record given to a ``background`` publisher has been put (always without one)."""
        return self._n_taken == self._n_queued

    def _publisher(self) -> None:
        """The publisher thread (``background``): puts what comes, in order, until the end marker."""
        q = self._queue
        assert q is not None
        while (item := q.get()) is not None:
            self._put(*item)
            self._n_taken += 1

    def _put(self, kind: str, record: Any, seq: int) -> None:
        try:
            payload = encode_record(record, kind=kind, spacecraft=self.spacecraft, seq=seq)
            self._latest[kind] = payload
            self._pubs[kind].put(payload)
        except Exception as exc:  # noqa: BLE001 - the estimator must never stop because of zenoh
            self.n_errors[kind] += 1
            self.last_error = f"{kind}: {type(exc).__name__}: {exc}"
            if self.n_errors[kind] == 1:
                log.warning("zenoh publish on %s failed (further failures counted only): %s",
                            key_for(self.spacecraft, kind), self.last_error)
            return
        self.n_published[kind] += 1

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            with query:
                self.n_queries += 1
                for kind, key in self._latest_keys.items():
                    payload = self._latest.get(kind)
                    if payload is not None and key.intersects(query.key_expr):
                        query.reply(key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:  # noqa: BLE001 - a bad query must not kill zenoh's callback thread
            log.warning("zenoh query %s not answered: %s", getattr(query, "selector", "?"), exc)

    # -- introspection ------------------------------------------------------------------------
    def latest(self, kind: str = "state") -> dict[str, Any] | None:
        """The latest payload of ``kind`` as published (decoded), or None."""
        payload = self._latest.get(kind)
        return None if payload is None else decode_payload(payload)

    def has_subscribers(self, kind: str = "state") -> bool:
        """Whether a subscriber matching ``hil/<sc>/<kind>`` is known to this session."""
        try:
            status: Any = self._pubs[kind].matching_status  # a MatchingStatus (the stub says bool)
            return bool(getattr(status, "matching", status))
        except zenoh.ZError:
            return False

    def stats(self) -> dict[str, Any]:
        """Counters for health records: puts and errors per kind, queries answered."""
        return {"n_published": dict(self.n_published), "n_errors": dict(self.n_errors),
                "n_dropped": dict(self.n_dropped), "n_queries": self.n_queries, "last_error": self.last_error}

    # -- shutdown -----------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare the liveliness token, queryable and publishers; close the session (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._queue is not None and self._thread is not None:  # what waits goes out first
            self._queue.put(None)
            self._thread.join(timeout=BACKGROUND_CLOSE_S)
        entities: list[Any] = [self._token, self._queryable, *self._pubs.values()]
        for entity in entities:
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare failed: %s", exc)
        if self._close_session:
            try:
                self.session.close()
            except zenoh.ZError as exc:
                log.debug("session close failed: %s", exc)

    def __enter__(self) -> ZenohSink:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


# ------------------------------------------------------------------ subscriber side

RecordCallback = Callable[[dict[str, Any]], None]
NameCallback = Callable[[str], None]


class ZenohWatcher:
    """Subscribe to an estimator's records and liveliness; query its latest state.

    Parameters
    ----------
    config : zenoh.Config | None
        Session config (``None``: ``zenoh_config(role="watch")``, i.e. connect to
        ``tcp/127.0.0.1:7447``, listen nowhere).
    spacecraft : str
        A spacecraft name or ``"*"`` for every estimator on the network.
    on_state, on_residual, on_health : callable(dict), optional
        Called with the decoded payload (record fields plus ``"pub"``), in the order the records
        were published: one subscriber, on ``hil/<sc>/<kind>`` for one kind given, on ``hil/<sc>/*``
        for several.  Called on zenoh's threads: keep them short, hand over to a
        queue.  Each payload also gets ``"rx_unix_s"`` (receive wall-clock time) in its ``pub``.
    on_alive, on_gone : callable(str), optional
        Called with the spacecraft name when its liveliness token appears / disappears
        (including tokens already present when the watcher starts).
    """

    def __init__(self, config: zenoh.Config | None = None, spacecraft: str = "*", *,
                 on_state: RecordCallback | None = None, on_residual: RecordCallback | None = None,
                 on_health: RecordCallback | None = None, on_alive: NameCallback | None = None,
                 on_gone: NameCallback | None = None) -> None:
        self.spacecraft = check_spacecraft(spacecraft, allow_wildcard=True)
        # the decoder's modules now, not in the first callback: zenoh runs the callbacks on one thread,
        # and the first records would wait behind the import
        from hil.io.schemas import decode_json  # noqa: F401

        self.session = open_session(config if config is not None else zenoh_config(role="watch"))
        self.n_bad_payloads = 0
        self.alive: set[str] = set()
        self._cond = threading.Condition()
        self._on_alive, self._on_gone = on_alive, on_gone
        self._subs: list[Any] = []
        wanted = {kind: self._wrap(cb) for kind, cb in
                  (("state", on_state), ("residual", on_residual), ("health", on_health)) if cb is not None}
        try:
            # One subscriber for all the kinds asked for: zenoh-python runs each subscriber's callbacks
            # on its own, so records of two subscribers can arrive in another order than published.
            if len(wanted) == 1:
                (kind, handler), = wanted.items()
                self._subs.append(self.session.declare_subscriber(key_for(self.spacecraft, kind), handler))
            elif wanted:
                def dispatch(sample: zenoh.Sample) -> None:
                    handler = wanted.get(str(sample.key_expr).rsplit("/", 1)[-1])
                    if handler is not None:
                        handler(sample)

                every_kind = f"{KEY_PREFIX}/{self.spacecraft}/*"
                self._subs.append(self.session.declare_subscriber(every_kind, dispatch))
            self._subs.append(self.session.liveliness().declare_subscriber(
                alive_key(self.spacecraft), self._on_liveliness, history=True))
        except zenoh.ZError as exc:
            self.session.close()
            raise TransportError(f"zenoh subscriptions failed: {_zerror_text(exc)}") from exc

    def _wrap(self, cb: RecordCallback) -> Callable[[zenoh.Sample], None]:
        def handler(sample: zenoh.Sample) -> None:
            t_rx = time.time()
            try:
                rec = decode_payload(sample.payload)
            except ValueError:  # includes JSON decode errors and bad UTF-8
                self.n_bad_payloads += 1
                return
            pub = rec.get("pub")
            if isinstance(pub, dict):
                pub["rx_unix_s"] = t_rx
            try:
                cb(rec)
            except Exception:  # noqa: BLE001 - keep zenoh's callback thread alive
                log.exception("watcher callback failed for %s", sample.key_expr)
        return handler

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        name = spacecraft_of_key(sample.key_expr)
        gone = sample.kind == zenoh.SampleKind.DELETE
        with self._cond:
            if gone:
                self.alive.discard(name)
            else:
                self.alive.add(name)
            self._cond.notify_all()
        cb = self._on_gone if gone else self._on_alive
        if cb is not None:
            try:
                cb(name)
            except Exception:  # noqa: BLE001
                log.exception("liveliness callback failed for %s", name)

    def wait_alive(self, timeout_s: float, spacecraft: str | None = None) -> bool:
        """Block until an estimator (``spacecraft``, default: any matching) is alive, or time out."""
        def ok() -> bool:
            return bool(self.alive) if spacecraft in (None, "*") else spacecraft in self.alive
        with self._cond:
            return self._cond.wait_for(ok, timeout=max(0.0, timeout_s))

    def wait_gone(self, timeout_s: float, spacecraft: str | None = None) -> bool:
        """Block until no estimator (or not ``spacecraft``) is alive, or time out."""
        def ok() -> bool:
            return not self.alive if spacecraft in (None, "*") else spacecraft not in self.alive
        with self._cond:
            return self._cond.wait_for(ok, timeout=max(0.0, timeout_s))

    def alive_now(self, timeout_s: float = 1.0) -> set[str]:
        """Spacecraft whose token answers a liveliness query now (independent of the subscription)."""
        names: set[str] = set()
        for reply in self.session.liveliness().get(alive_key(self.spacecraft), timeout=timeout_s):
            if reply.ok is not None:
                names.add(spacecraft_of_key(reply.ok.key_expr))
        return names

    def get_latest_all(self, kind: str = "state", timeout_s: float = 2.0) -> dict[str, dict[str, Any]]:
        """Query ``hil/<sc>/<kind>/latest``: the latest payload per spacecraft that answered."""
        out: dict[str, dict[str, Any]] = {}
        replies = self.session.get(latest_key(self.spacecraft, kind), timeout=timeout_s,
                                   consolidation=zenoh.ConsolidationMode.NONE)
        for reply in replies:
            sample = reply.ok
            if sample is None:
                continue
            try:
                rec = decode_payload(sample.payload)
            except ValueError:
                self.n_bad_payloads += 1
                continue
            name = spacecraft_of_key(sample.key_expr)
            prev = out.get(name)
            if prev is None or _pub_time(rec) >= _pub_time(prev):
                out[name] = rec
        return out

    def get_latest(self, kind: str = "state", timeout_s: float = 2.0) -> dict[str, Any] | None:
        """The most recently published ``kind`` payload among those answering, or None."""
        found = self.get_latest_all(kind, timeout_s)
        return max(found.values(), key=_pub_time) if found else None

    def close(self) -> None:
        """Undeclare the subscriptions and close the session (idempotent)."""
        if self.session.is_closed():
            return
        for s in self._subs:
            try:
                s.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare failed: %s", exc)
        self.session.close()

    def __enter__(self) -> ZenohWatcher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _pub_time(rec: Mapping[str, Any]) -> float:
    pub = rec.get("pub")
    t = pub.get("t_unix_s") if isinstance(pub, Mapping) else None
    return float(t) if isinstance(t, (int, float)) else -math.inf
