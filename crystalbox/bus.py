"""The small bus interface services talk to; the only module that imports :mod:`zenoh`.

:class:`Bus` wraps one Zenoh session and offers what the workers and the dispatcher
need: queryables (with a callback responder or an inbox the main thread drains),
liveliness tokens and their watchers, requests with a completion callback and a
cancellation handle, and a blocking fetch. Payloads are ``bytes`` in and out.

Configuration (measured on Zenoh 1.10; see ``docs/protocol.md``):

- multicast scouting is off and ``scouting/delay`` is 0 in every session;
- clients use ``connect/timeout_ms = -1`` so a client opened before its router waits
  for it instead of failing at once;
- ``transport/link/rx/max_message_size`` is set explicitly: Zenoh drops a larger
  message *silently*, so callers treat a missing reply as a possible oversize drop;
- workers set ``transport/link/tx/lease`` to a few seconds, so a frozen worker's
  liveliness token is withdrawn after that long (a killed one's within milliseconds).
"""

from __future__ import annotations

import json
import logging
import queue
import signal
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

logger = logging.getLogger(__name__)

DEFAULT_MAX_MESSAGE_SIZE = 16 * 1024 * 1024
WORKER_LEASE_MS = 2500
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` with a port that was free a moment ago (bind port 0, read it back)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        port = probe.getsockname()[1]
    return f"tcp/{host}:{port}"


def _base_config(mode: str, max_message_size: int) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/delay", "0")
    config.insert_json5("transport/link/rx/max_message_size", str(int(max_message_size)))
    return config


def router_config(listen: str, *, max_message_size: int = DEFAULT_MAX_MESSAGE_SIZE) -> zenoh.Config:
    """A router session listening on ``listen`` only (e.g. ``tcp/127.0.0.1:7447``)."""
    config = _base_config("router", max_message_size)
    config.insert_json5("listen/endpoints", json.dumps([listen]))
    config.insert_json5("connect/endpoints", "[]")
    return config


def client_config(
    connect: str, *, lease_ms: int | None = None, max_message_size: int = DEFAULT_MAX_MESSAGE_SIZE
) -> zenoh.Config:
    """A client session of the router at ``connect``; it listens on nothing.

    ``lease_ms`` sets ``transport/link/tx/lease`` (workers: :data:`WORKER_LEASE_MS`).
    """
    config = _base_config("client", max_message_size)
    config.insert_json5("connect/endpoints", json.dumps([connect]))
    config.insert_json5("connect/timeout_ms", "-1")
    config.insert_json5("listen/endpoints", "[]")
    if lease_ms is not None:
        config.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return config


class Declaration:
    """Something declared on the bus (queryable, token, watcher); :meth:`close` withdraws it."""

    def __init__(self, entity: object, what: str) -> None:
        self._entity = entity
        self._what = what

    def close(self) -> None:
        entity, self._entity = self._entity, None
        if entity is not None:
            try:
                entity.undeclare()
            except zenoh.ZError as error:  # the session is already closed
                logger.debug("undeclaring %s: %s", self._what, error)


class Cancel:
    """Cancels every request it was given to (a Zenoh cancellation token)."""

    def __init__(self) -> None:
        self._token = zenoh.CancellationToken()

    def cancel(self) -> None:
        self._token.cancel()

    @property
    def cancelled(self) -> bool:
        return self._token.is_cancelled


@dataclass(slots=True)
class Incoming:
    """One query taken from an inbox: its payload, and a way to answer it once."""

    key: str
    payload: bytes | None
    _query: object

    def send(self, data: bytes) -> None:
        """Send one reply and keep the query open (several replies, then :meth:`finish`)."""
        if self._query is not None:
            self._query.reply(self.key, data)

    def reply(self, data: bytes) -> None:
        """Send ``data`` as the reply and finish the query."""
        try:
            self.send(data)
        finally:
            self.finish()

    def finish(self) -> None:
        """Finish the query without a reply (the asker's request completes empty)."""
        query, self._query = self._query, None
        if query is not None:
            query.drop()


def _payload(zbytes: object) -> bytes | None:
    return None if zbytes is None else zbytes.to_bytes()


class Bus:
    """One Zenoh session. Open with :meth:`client` or :meth:`router`; close with :meth:`close`."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session

    @classmethod
    def client(cls, connect: str, *, lease_ms: int | None = None,
               max_message_size: int = DEFAULT_MAX_MESSAGE_SIZE) -> Bus:
        """A client session of the router at ``connect`` (waits for the router to appear)."""
        return cls(zenoh.open(client_config(connect, lease_ms=lease_ms, max_message_size=max_message_size)))

    @classmethod
    def router(cls, listen: str = DEFAULT_ROUTER_ENDPOINT, *,
               max_message_size: int = DEFAULT_MAX_MESSAGE_SIZE) -> Bus:
        """A router session listening on ``listen`` (no separate zenohd needed)."""
        return cls(zenoh.open(router_config(listen, max_message_size=max_message_size)))

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        session, self._session = self._session, None
        if session is not None:
            session.close()

    # ---------------------------------------------------------------- serving

    def serve(self, key: str, responder: Callable[[bytes | None], bytes | None]) -> Declaration:
        """Answer queries on ``key`` with ``responder(payload)`` on Zenoh's thread (keep it quick).

        A responder that returns None, or raises, leaves the query unanswered (logged).
        """
        def on_query(query: zenoh.Query) -> None:
            try:
                answer = responder(_payload(query.payload))
                if answer is not None:
                    query.reply(key, answer)
            except Exception:  # a responder bug must not kill Zenoh's thread
                logger.exception("responder for %s failed", key)
            finally:
                query.drop()

        return Declaration(self._session.declare_queryable(key, on_query), f"queryable {key}")

    def serve_inbox(self, key: str, inbox: queue.Queue) -> Declaration:
        """Put every query on ``key`` into ``inbox`` as an :class:`Incoming`; the caller answers."""
        def on_query(query: zenoh.Query) -> None:
            inbox.put(Incoming(key=key, payload=_payload(query.payload), _query=query))

        return Declaration(self._session.declare_queryable(key, on_query), f"queryable {key}")

    def declare_token(self, key: str) -> Declaration:
        """A liveliness token at ``key``: present while this session lives."""
        return Declaration(self._session.liveliness().declare_token(key), f"token {key}")

    def watch_tokens(self, selector: str, on_join: Callable[[str], None],
                     on_leave: Callable[[str], None]) -> Declaration:
        """Report tokens matching ``selector`` appearing (existing ones too) and disappearing."""
        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                on_join(key)
            else:
                on_leave(key)

        subscriber = self._session.liveliness().declare_subscriber(selector, on_sample, history=True)
        return Declaration(subscriber, f"token watcher {selector}")

    # ---------------------------------------------------------------- asking

    def request(self, key: str, payload: bytes, *, on_reply: Callable[[bytes], None],
                on_done: Callable[[], None], timeout: float, cancel: Cancel | None = None) -> None:
        """Send one query; ``on_reply(bytes)`` per reply, then ``on_done()`` exactly once.

        Both run on Zenoh's threads: record and return, never send from them. ``on_done``
        comes after the last reply, on timeout, on cancellation, or at once when nobody
        serves ``key``. An error reply is logged and not passed on.
        """
        def on_answer(reply: zenoh.Reply) -> None:
            sample = reply.ok
            if sample is None:
                logger.debug("error reply on %s: %r", key, _payload(reply.err.payload))
                return
            on_reply(sample.payload.to_bytes())

        handler = zenoh.handlers.Callback(on_answer, on_done)
        self._session.get(
            key, handler, payload=payload, timeout=float(timeout),
            target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
            cancellation_token=None if cancel is None else cancel._token,
        )

    def fetch(self, key: str, *, payload: bytes | None = None, timeout: float) -> list[bytes]:
        """Query ``key`` and wait (at most ``timeout`` seconds) for every reply."""
        replies = self._session.get(
            key, payload=payload, timeout=float(timeout),
            target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
        )
        answers = []
        for reply in replies:
            if reply.ok is not None:
                answers.append(reply.ok.payload.to_bytes())
        return answers


def run_router(listen: str = DEFAULT_ROUTER_ENDPOINT, *, stop: threading.Event | None = None) -> None:
    """Run a standalone router on ``listen`` until SIGTERM/SIGINT (or ``stop`` is set).

    ``crystalbox router --listen ENDPOINT``. Port 0 is not read back by Zenoh 1.10's
    Python API: pick one with :func:`free_tcp_endpoint` instead.
    """
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    else:
        previous = {}
    try:
        with Bus.router(listen):
            logger.info("router listening on %s", listen)
            while not stop.wait(timeout=0.5):  # wakes to let signal handlers run
                pass
        logger.info("router on %s stopped", listen)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
