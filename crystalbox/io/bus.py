"""The small bus interface services talk to; the only module that imports :mod:`zenoh`.

:class:`Bus` wraps one Zenoh session and offers what the workers and the dispatcher
need: queryables (with a callback responder or an inbox the main thread drains),
liveliness tokens and their watchers, requests with a completion callback and a
cancellation handle, and a blocking fetch. Payloads are ``bytes`` in and out.

Configuration (measured on Zenoh 1.10; see ``docs/protocol.md``):

- multicast scouting is off and ``scouting/delay`` is 0 in every session;
- clients use ``connect/timeout_ms = -1`` so a client opened before its router waits
  for it instead of failing at once, retrying every 0.25 s backing off to 2 s
  (``connect/retry``), and logs every :data:`CONNECT_WARNING_PERIOD` s while it waits
  (a router that refuses its credentials looks the same from here);
- ``transport/link/rx/max_message_size`` is set explicitly: Zenoh drops a larger
  message *silently*, so callers treat a missing reply as a possible oversize drop;
- workers set ``transport/link/tx/lease`` to a few seconds, so a frozen worker's
  liveliness token is withdrawn after that long (a killed one's within milliseconds);
- routers keep a read-only admin space (``adminspace``), where a dispatcher reads which
  session holds a worker's token (:meth:`Bus.token_holders`).

Security (``deploy/README.md``, ``docs/security.md``) is one switch: a :class:`BusSettings`
loaded from a small TOML file (:func:`load_bus_settings`), named by the environment variable
:data:`BUS_CONFIG_ENV` or passed explicitly. It turns on any of mutual TLS
(``transport/link/tls/*``, ``tls/HOST:PORT`` endpoints), user/password authentication
(``transport/auth/usrpwd/*``) and, on the router, Zenoh access control
(``access_control``: deny by default; each worker identity may serve its own worker ids'
keys only, only coordinators may query them). A router refuses a non-loopback endpoint
without TLS unless told ``insecure`` (:func:`check_listen_endpoints`). Every key was
read from the installed Zenoh 1.10's own schema (``zenoh.Config().get_json(key)``), and
Zenoh rejects unknown keys and fields when they are inserted, so a misspelt key fails at
:func:`router_config` / :func:`client_config`.
"""

from __future__ import annotations

import dataclasses
import difflib
import ipaddress
import json
import logging
import os
import queue
import signal
import socket
import threading
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from ..errors import ConfigError, CrystalboxError, ProtocolError
from .endpoints import BUS_CONFIG_ENV, DEFAULT_ROUTER_ENDPOINT
from .keys import check_worker_identity, owned_worker_ids

logger = logging.getLogger(__name__)

DEFAULT_MAX_MESSAGE_SIZE = 16 * 1024 * 1024
WORKER_LEASE_MS = 2500
CONNECT_WARNING_PERIOD = 10.0
CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2}
ADMIN_SPACE = {"enabled": True, "permissions": {"read": True, "write": False}}


class BusConfigError(ConfigError):
    """A bus settings file or an endpoint is malformed; the message names the key and says what to change."""


class BusConnectError(CrystalboxError):
    """A session could not be opened (or the caller gave up waiting for its router)."""


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` with a port that was free a moment ago (bind port 0, read it back)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        port = probe.getsockname()[1]
    return f"tcp/{host}:{port}"


# ------------------------------------------------------------------------------ endpoints


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A Zenoh locator ``<protocol>/<host>:<port>`` (metadata after ``?`` / ``#`` is kept as given)."""

    protocol: str
    host: str
    port: int
    text: str

    @property
    def loopback(self) -> bool:
        """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1); 0.0.0.0 and :: are not."""
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False


def parse_endpoint(text: str) -> Endpoint:
    """Split ``tcp/127.0.0.1:7447``, ``tls/[::1]:7447`` or ``tls/head.example:7447``.

    Raises
    ------
    BusConfigError
        If it is not ``<tcp|tls>/<host>:<port>`` with a port in 1-65535 (0: Zenoh 1.10's
        Python API does not read the bound port back; use :func:`free_tcp_endpoint`).
    """
    body = text.split("?", 1)[0].split("#", 1)[0]
    protocol, slash, address = body.partition("/")
    host, colon, port_text = address.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not slash or not colon or not host or protocol not in ("tcp", "tls"):
        raise BusConfigError(f"endpoint {text!r}: expected tcp/HOST:PORT or tls/HOST:PORT, "
                             f"e.g. {DEFAULT_ROUTER_ENDPOINT}")
    if not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise BusConfigError(f"endpoint {text!r}: the port must be 1-65535, got {port_text!r}")
    return Endpoint(protocol=protocol, host=host, port=int(port_text), text=text)


# ------------------------------------------------------------------------------ settings


@dataclass(frozen=True, slots=True, kw_only=True)
class TlsSettings:
    """Mutual TLS: the CA that signs every bus certificate, and this host's certificate and key.

    One certificate serves both roles (listening and connecting): ``deploy/make-certs.sh``
    makes certificates valid for TLS server and client use, with the host's addresses as
    subject alternative names (clients check the router's; ``verify_name_on_connect``).
    """

    ca: Path
    certificate: Path
    private_key: Path


@dataclass(frozen=True, slots=True, kw_only=True)
class Credentials:
    """User/password authentication of this session (``transport/auth/usrpwd``)."""

    user: str
    password: str = dataclasses.field(repr=False)


@dataclass(frozen=True, slots=True, kw_only=True)
class Subject:
    """Who a role is: certificate common names and/or user names.

    Zenoh matches a session against the lists' product: any name of a list, and every
    list given (names *and* users when both are set).
    """

    cert_common_names: tuple[str, ...] = ()
    usernames: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.cert_common_names and not self.usernames:
            raise BusConfigError("an access-control subject needs cert_common_names or usernames "
                                 "(an empty subject would match every session)")

    def to_zenoh(self, subject_id: str) -> dict[str, Any]:
        subject: dict[str, Any] = {"id": subject_id}
        if self.cert_common_names:
            subject["cert_common_names"] = list(self.cert_common_names)
        if self.usernames:
            subject["usernames"] = list(self.usernames)
        return subject


@dataclass(frozen=True, slots=True, kw_only=True)
class AccessControl:
    """The router's access-control roles (deny by default).

    *Workers*: every worker **identity** is a subject of its own: each user name of
    ``workers.usernames`` (a session must then also present one of
    ``workers.cert_common_names`` when those are listed), or, with no user names, each
    certificate common name of ``workers.cert_common_names``. An identity owns the worker
    ids ``<identity>`` and ``<identity>.<anything>`` (:func:`~crystalbox.io.keys.owned_worker_ids`)
    and may declare queryables and liveliness tokens, be asked and answer on those ids'
    ``crystalbox/eval/`` and ``crystalbox/workers/`` keys only, and fetch problems.
    Zenoh checks that a declared key expression is *included* in a rule's, so a worker's
    ``eval/*`` or ``eval/**`` queryable, or one on another identity's id, is refused by the
    router (it never receives a query meant for another worker).

    *Coordinators* (and analysis services) may query evaluation keys, watch worker tokens
    and read which session holds one (the router's admin space, ``@/<router>/router/token/``),
    serve problems, publish and receive fronts, and serve evaluation keys of any id (the
    local workers of ``crystalbox run`` log in as the coordinator). Sessions of the
    router's own process (the embedded router of ``crystalbox run``) are not filtered.
    """

    coordinators: Subject
    workers: Subject

    def __post_init__(self) -> None:
        for identity in self.worker_identities:
            try:
                check_worker_identity(identity)
            except ProtocolError:
                listed = "worker_usernames" if self.workers.usernames else "worker_cert_common_names"
                raise BusConfigError(
                    f"access_control.{listed}: {identity!r} cannot own worker ids: a worker identity is 1-64 of "
                    "[A-Za-z0-9_-] (no '.': worker ids are <identity> and <identity>.<anything>)") from None
        for names, what in ((self.workers.usernames, "usernames"),
                            (self.workers.cert_common_names, "cert_common_names")):
            both = sorted(set(names) & set(getattr(self.coordinators, what)))
            if both:
                raise BusConfigError(f"access_control: {', '.join(map(repr, both))} listed both as coordinator_{what} "
                                     f"and worker_{what}: a worker identity must not have a coordinator's rights")

    @property
    def worker_identities(self) -> tuple[str, ...]:
        """The identities that own worker ids: the worker user names, else the worker certificate names."""
        return self.workers.usernames or self.workers.cert_common_names

    def worker_subject(self, identity: str) -> Subject:
        """Who ``identity`` is: that user (with one of the worker certificates, if listed), or that certificate."""
        if self.workers.usernames:
            return Subject(cert_common_names=self.workers.cert_common_names, usernames=(identity,))
        return Subject(cert_common_names=(identity,))

    def to_zenoh(self) -> dict[str, Any]:
        """The ``access_control`` section of a Zenoh 1.10 configuration."""
        rules = [dict(rule, permission="allow") for rule in _SHARED_RULES]
        subjects = [self.coordinators.to_zenoh("crystalbox-coordinators")]
        policies = [{"id": "coordinators", "subjects": ["crystalbox-coordinators"], "rules": list(_COORDINATOR_RULES)}]
        for identity in self.worker_identities:
            owned = owned_worker_ids(identity)
            serves, asked = f"worker {identity} serves its ids", f"worker {identity} is asked on its ids"
            rules += [
                {"id": serves, "permission": "allow", "flows": ["ingress"],
                 "messages": ["declare_queryable", "liveliness_token", "reply"],
                 "key_exprs": _keys(*(f"eval/{worker}" for worker in owned),
                                    *(f"workers/{worker}" for worker in owned))},
                {"id": asked, "permission": "allow", "flows": ["egress"], "messages": ["query"],
                 "key_exprs": _keys(*(f"eval/{worker}" for worker in owned))},
            ]
            subjects.append(self.worker_subject(identity).to_zenoh(f"worker {identity}"))
            policies.append({"id": f"worker {identity}", "subjects": [f"worker {identity}"],
                             "rules": [serves, asked, *_WORKER_RULES]})
        return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                "policies": policies}


def _keys(*suffixes: str) -> list[str]:
    # ``**/`` so the rules hold in every namespace (``**`` also matches no chunk at all).
    return [f"**/crystalbox/{suffix}" for suffix in suffixes]


# Where the router's admin space says which sessions hold a worker's liveliness token.
_TOKEN_HOLDERS = "@/*/router/token/**/crystalbox/workers/*"

# Flows are from the router's side: ingress is what a session sends to the router,
# egress what the router forwards to it. A worker's evaluation queries come *in* from a
# coordinator and go *out* to the worker; its replies come in from the worker and go out
# to the coordinator. Each worker identity's own "serves" and "is-asked" rules are made
# by :meth:`AccessControl.to_zenoh`.
_SHARED_RULES: tuple[dict[str, Any], ...] = (
    {"id": "worker-fetches-problems", "flows": ["ingress"], "messages": ["query"], "key_exprs": _keys("problem/*")},
    {"id": "worker-gets-problems", "flows": ["egress"], "messages": ["reply", "declare_queryable"],
     "key_exprs": _keys("problem/*")},
    {"id": "coordinator-serves-workers", "flows": ["ingress"],
     "messages": ["declare_queryable", "liveliness_token", "reply"], "key_exprs": _keys("eval/*", "workers/*")},
    {"id": "coordinator-is-asked-evaluations", "flows": ["egress"], "messages": ["query"],
     "key_exprs": _keys("eval/*")},
    {"id": "coordinator-asks", "flows": ["ingress"],
     "messages": ["query", "declare_liveliness_subscriber", "liveliness_query"],
     "key_exprs": _keys("eval/*", "workers/*")},
    {"id": "coordinator-is-answered", "flows": ["egress"],
     "messages": ["reply", "liveliness_token", "declare_queryable"], "key_exprs": _keys("eval/*", "workers/*")},
    {"id": "coordinator-reads-token-holders", "flows": ["ingress"], "messages": ["query"],
     "key_exprs": [_TOKEN_HOLDERS]},
    {"id": "coordinator-gets-token-holders", "flows": ["egress"], "messages": ["reply"], "key_exprs": [_TOKEN_HOLDERS]},
    {"id": "coordinator-serves-problems", "flows": ["ingress"], "messages": ["declare_queryable", "reply"],
     "key_exprs": _keys("problem/*")},
    {"id": "coordinator-is-asked-problems", "flows": ["egress"], "messages": ["query"],
     "key_exprs": _keys("problem/*")},
    {"id": "fronts", "flows": ["ingress", "egress"], "messages": ["query", "reply", "declare_queryable"],
     "key_exprs": _keys("front")},
)
_WORKER_RULES = ("worker-fetches-problems", "worker-gets-problems")
_COORDINATOR_RULES = tuple(rule["id"] for rule in _SHARED_RULES)


@dataclass(frozen=True, slots=True, kw_only=True)
class BusSettings:
    """How sessions authenticate and what the router admits; the default is an open bus.

    Parameters
    ----------
    tls
        Mutual TLS: endpoints must then be ``tls/HOST:PORT``.
    credentials
        This session's user and password.
    users_file
        Router only: the ``user:password`` lines it admits (``transport/auth/usrpwd/dictionary_file``).
    access_control
        Router only: the roles of :class:`AccessControl`; needs ``tls`` or ``users_file``
        (subjects are matched by certificate name or user name).
    source
        Where the settings were read from (for log lines).
    """

    tls: TlsSettings | None = None
    credentials: Credentials | None = None
    users_file: Path | None = None
    access_control: AccessControl | None = None
    source: str | None = None

    def __post_init__(self) -> None:
        if self.access_control is not None and self.tls is None and self.users_file is None:
            raise BusConfigError("[access_control] needs [tls] or [auth] users_file: without authentication no "
                                 "session can be told apart")

    def describe(self) -> str:
        """``mutual TLS, user/password, access control`` (what is on), or ``no TLS, no authentication``."""
        parts = []
        if self.tls is not None:
            parts.append("mutual TLS")
        if self.credentials is not None or self.users_file is not None:
            parts.append("user/password")
        if self.access_control is not None:
            parts.append("access control")
        return ", ".join(parts) if parts else "no TLS, no authentication"

    @property
    def worker_identity(self) -> str | None:
        """The identity a router's access control knows this session's worker ids by: its user name, if any.

        A worker process with credentials takes an id it owns (``<user>`` or
        ``<user>.<anything>``, :func:`~crystalbox.io.keys.worker_id_of`); with certificate
        names only, the worker must be given such an id (``--worker-id <CN>.<suffix>``).
        """
        return None if self.credentials is None else self.credentials.user

    def check_endpoint(self, endpoint: str) -> Endpoint:
        """Parse ``endpoint`` and check that its protocol agrees with :attr:`tls`.

        Raises
        ------
        BusConfigError
            For a ``tcp/`` endpoint with TLS on (it would be unencrypted) or a ``tls/`` one without.
        """
        parsed = parse_endpoint(endpoint)
        if self.tls is not None and parsed.protocol != "tls":
            raise BusConfigError(f"endpoint {endpoint!r}: with [tls] in {self.source or 'the bus settings'}, "
                                 f"use tls/{parsed.host}:{parsed.port}")
        if self.tls is None and parsed.protocol == "tls":
            raise BusConfigError(f"endpoint {endpoint!r} needs a [tls] section in the bus settings "
                                 f"(set {BUS_CONFIG_ENV}), or use tcp/{parsed.host}:{parsed.port}")
        return parsed


OPEN_BUS = BusSettings()


def check_listen_endpoints(listen: str | Sequence[str], settings: BusSettings, *,
                           insecure: bool = False) -> list[Endpoint]:
    """The router endpoints ``listen``, checked before anything is opened.

    Loopback endpoints (``127.0.0.0/8``, ``::1``, ``localhost``) may go without TLS. Any
    other (``0.0.0.0``, ``::``, an interface address, a host name) needs ``settings.tls``,
    unless ``insecure``: then it is allowed with a warning, since the traffic is in clear
    and, without a users file, anyone who reaches the port can join the bus, serve fake
    results or read the work.

    Raises
    ------
    BusConfigError
        If an endpoint is malformed, its protocol disagrees with ``settings.tls``, or it is
        a non-loopback endpoint without TLS and ``insecure`` is False.
    """
    endpoints = [settings.check_endpoint(endpoint) for endpoint in _endpoints(listen)]
    for endpoint in endpoints:
        if settings.tls is not None or endpoint.loopback:
            continue
        exposure = "" if settings.users_file else " and anyone who reaches it can join the bus"
        if not insecure:
            raise BusConfigError(
                f"refusing to listen on {endpoint.text} without TLS: it is not a loopback address, the traffic "
                f"would be in clear{exposure}. Use a TLS bus config (`crystalbox --bus-config "
                f"deploy/bus/router.toml ...` with tls/{endpoint.host}:{endpoint.port}, see deploy/README.md) "
                f"or pass `--insecure` (a private network you trust)")
        logger.warning("router listens on %s without TLS (--insecure): traffic is unencrypted%s; see "
                       "deploy/README.md (set %s to a bus settings file with [tls])", endpoint.text, exposure,
                       BUS_CONFIG_ENV)
    return endpoints

_SECTIONS: dict[str, tuple[str, ...]] = {
    "tls": ("ca", "certificate", "private_key"),
    "auth": ("user", "password", "users_file"),
    "access_control": ("coordinator_cert_common_names", "coordinator_usernames", "worker_cert_common_names",
                       "worker_usernames"),
}


def _unknown(what: str, name: str, known: Sequence[str]) -> BusConfigError:
    close = difflib.get_close_matches(name, list(known), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else f"; known: {', '.join(known)}"
    return BusConfigError(f"unknown {what} {name!r}{hint}")


def parse_bus_settings(data: Mapping[str, Any], *, base: Path = Path("."), source: str | None = None) -> BusSettings:
    """Bus settings from a parsed TOML mapping; relative paths are taken from ``base``.

    Raises
    ------
    BusConfigError
        On unknown sections or keys, wrong types, missing files, or an incomplete section.
    """
    where = source or "bus settings"
    for section, table in data.items():
        if section not in _SECTIONS:
            raise _unknown(f"section in {where}:", section, list(_SECTIONS))
        if not isinstance(table, Mapping):
            raise BusConfigError(f"{where}: [{section}] must be a table")
        for key in table:
            if key not in _SECTIONS[section]:
                raise _unknown(f"key in [{section}] of {where}:", key, _SECTIONS[section])

    def text(section: str, key: str) -> str | None:
        value = data.get(section, {}).get(key)
        if value is not None and (not isinstance(value, str) or not value):
            raise BusConfigError(f"{where}: {section}.{key} must be a non-empty string, got {value!r}")
        return value

    def path(section: str, key: str) -> Path | None:
        value = text(section, key)
        if value is None:
            return None
        resolved = (base / Path(value).expanduser()).resolve()
        if not resolved.is_file():
            raise BusConfigError(f"{where}: {section}.{key} = {value!r}: no such file ({resolved})")
        return resolved

    def names(key: str) -> tuple[str, ...]:
        value = data.get("access_control", {}).get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise BusConfigError(f"{where}: access_control.{key} must be a list of non-empty strings, got {value!r}")
        return tuple(value)

    tls = None
    if "tls" in data:
        missing = [k for k in _SECTIONS["tls"] if data["tls"].get(k) is None]
        if missing:
            raise BusConfigError(f"{where}: [tls] needs {', '.join('tls.' + k for k in missing)} "
                                 "(paths to the CA certificate, this host's certificate and its key)")
        tls = TlsSettings(ca=path("tls", "ca"), certificate=path("tls", "certificate"),
                          private_key=path("tls", "private_key"))
    user, password = text("auth", "user"), text("auth", "password")
    if (user is None) != (password is None):
        raise BusConfigError(f"{where}: auth.user and auth.password go together (set both or neither)")
    credentials = None if user is None else Credentials(user=user, password=password)
    users_file = path("auth", "users_file")
    access = None
    if "access_control" in data:
        try:
            access = AccessControl(
                coordinators=Subject(cert_common_names=names("coordinator_cert_common_names"),
                                     usernames=names("coordinator_usernames")),
                workers=Subject(cert_common_names=names("worker_cert_common_names"),
                                usernames=names("worker_usernames")),
            )
        except BusConfigError as error:
            raise BusConfigError(f"{where}: [access_control]: {error} (set coordinator_* and worker_* names)") from None
    return BusSettings(tls=tls, credentials=credentials, users_file=users_file, access_control=access,
                       source=source)


def load_bus_settings(path: str | Path) -> BusSettings:
    """Read a bus settings file (TOML: ``[tls]``, ``[auth]``, ``[access_control]``; ``deploy/README.md``).

    Raises
    ------
    BusConfigError
        If the file cannot be read or parsed, or a key is unknown, mistyped or names a missing file.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise BusConfigError(f"bus settings {path}: {error.strerror or error}") from None
    except tomllib.TOMLDecodeError as error:
        raise BusConfigError(f"bus settings {path}: {error}") from None
    return parse_bus_settings(data, base=path.resolve().parent, source=str(path))


def bus_settings_from_env(environ: Mapping[str, str] = os.environ) -> BusSettings:
    """The settings named by ``$CRYSTALBOX_BUS_CONFIG``, or :data:`OPEN_BUS` when it is unset or empty."""
    path = environ.get(BUS_CONFIG_ENV, "")
    return load_bus_settings(path) if path else OPEN_BUS


def _base_config(mode: str, max_message_size: int, settings: BusSettings) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/delay", "0")
    config.insert_json5("transport/link/rx/max_message_size", str(int(max_message_size)))
    if settings.tls is not None:
        tls = settings.tls
        config.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate": str(tls.ca),
            "listen_certificate": str(tls.certificate),
            "listen_private_key": str(tls.private_key),
            "connect_certificate": str(tls.certificate),
            "connect_private_key": str(tls.private_key),
            "enable_mtls": True,
            "verify_name_on_connect": True,
        }))
    if settings.credentials is not None:
        config.insert_json5("transport/auth/usrpwd/user", json.dumps(settings.credentials.user))
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(settings.credentials.password))
    return config


def _endpoints(endpoints: str | Sequence[str]) -> list[str]:
    listed = [endpoints] if isinstance(endpoints, str) else list(endpoints)
    if not listed:
        raise BusConfigError("a router needs at least one endpoint to listen on")
    return listed


def router_config(listen: str | Sequence[str], *, max_message_size: int = DEFAULT_MAX_MESSAGE_SIZE,
                  settings: BusSettings = OPEN_BUS) -> zenoh.Config:
    """A router session listening on ``listen`` only (one endpoint or several, e.g. one per interface).

    Raises
    ------
    BusConfigError
        If an endpoint is malformed or its protocol disagrees with ``settings.tls``.
    """
    endpoints = _endpoints(listen)
    for endpoint in endpoints:
        settings.check_endpoint(endpoint)
    config = _base_config("router", max_message_size, settings)
    config.insert_json5("listen/endpoints", json.dumps(endpoints))
    config.insert_json5("connect/endpoints", "[]")
    # Read-only admin space: it tells a dispatcher which session holds a worker's token
    # (:meth:`Bus.token_holders`); with access control only coordinators may read it.
    config.insert_json5("adminspace", json.dumps(ADMIN_SPACE))
    if settings.users_file is not None:
        config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(settings.users_file)))
    if settings.access_control is not None:
        config.insert_json5("access_control", json.dumps(settings.access_control.to_zenoh()))
    return config


def client_config(connect: str, *, lease_ms: int | None = None, max_message_size: int = DEFAULT_MAX_MESSAGE_SIZE,
                  settings: BusSettings = OPEN_BUS) -> zenoh.Config:
    """A client session of the router at ``connect``; it listens on nothing.

    ``lease_ms`` sets ``transport/link/tx/lease`` (workers: :data:`WORKER_LEASE_MS`).

    Raises
    ------
    BusConfigError
        If ``connect`` is malformed or its protocol disagrees with ``settings.tls``.
    """
    settings.check_endpoint(connect)
    config = _base_config("client", max_message_size, settings)
    config.insert_json5("connect/endpoints", json.dumps([connect]))
    config.insert_json5("connect/timeout_ms", "-1")
    # Retry every 0.25 s, backing off to 2 s: a worker joins soon after its router comes up.
    config.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    config.insert_json5("listen/endpoints", "[]")
    if lease_ms is not None:
        config.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return config


def _open_client(config: zenoh.Config, connect: str, settings: BusSettings,
                 give_up: threading.Event | None) -> zenoh.Session:
    """``zenoh.open`` on a helper thread, so the caller can log while it waits and give up on a signal."""
    opened: queue.Queue = queue.Queue(maxsize=1)
    abandoned = threading.Event()
    handover = threading.Lock()  # the session goes to the caller, or is closed: never both, never neither

    def open_session() -> None:
        try:
            session = zenoh.open(config)
        except Exception as error:  # handed to the caller, who raises it
            opened.put(("error", error))
            return
        with handover:
            if not abandoned.is_set():
                opened.put(("ok", session))
                return
        session.close()  # the caller gave up before the router answered

    threading.Thread(target=open_session, name=f"zenoh-open {connect}", daemon=True).start()
    started = time.monotonic()
    next_warning = started + CONNECT_WARNING_PERIOD
    while True:
        try:
            # Short waits when the caller may give up (a signal sets ``give_up`` between them).
            kind, value = opened.get(timeout=0.25 if give_up is not None else CONNECT_WARNING_PERIOD)
        except queue.Empty:
            if give_up is not None and give_up.is_set():
                with handover:
                    abandoned.set()
                    try:  # it may have opened in the meantime
                        kind, value = opened.get_nowait()
                    except queue.Empty:
                        kind = None
                if kind == "ok":
                    value.close()
                raise BusConnectError(f"gave up connecting to {connect}") from None
            now = time.monotonic()
            if now >= next_warning:
                logger.warning("still connecting to %s (%s) after %.0f s: the router is not up, not reachable, "
                               "or refuses this session's certificate or credentials", connect,
                               settings.describe(), now - started)
                next_warning = now + CONNECT_WARNING_PERIOD
            continue
        if kind == "error":
            raise BusConnectError(f"cannot open a session of {connect}: {value}") from value
        return value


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


@dataclass(frozen=True, slots=True)
class ReplyOrigin:
    """Where a reply came from: the key expression it was sent on, and the replying session.

    ``session`` is the replier's Zenoh session id (hex) as its Zenoh library states it
    (``Reply.replier_id``; None if Zenoh gave none). A stock Zenoh library states its
    own; the router does not check it, so a modified one could state another's.
    """

    key: str
    session: str | None


def _replier(reply: zenoh.Reply) -> str | None:
    replier = reply.replier_id
    return None if replier is None else str(replier.zid)


class Bus:
    """One Zenoh session. Open with :meth:`client` or :meth:`router`; close with :meth:`close`."""

    def __init__(self, session: zenoh.Session, *, is_router: bool = False) -> None:
        self._session = session
        self._is_router = is_router

    @classmethod
    def client(cls, connect: str, *, lease_ms: int | None = None,
               max_message_size: int = DEFAULT_MAX_MESSAGE_SIZE, settings: BusSettings | None = None,
               give_up: threading.Event | None = None) -> Bus:
        """A client session of the router at ``connect`` (waits for the router to appear).

        Parameters
        ----------
        connect
            The router's endpoint, ``tcp/HOST:PORT`` (``tls/HOST:PORT`` with TLS on).
        lease_ms
            ``transport/link/tx/lease``; workers use :data:`WORKER_LEASE_MS`.
        max_message_size
            ``transport/link/rx/max_message_size`` (larger messages are dropped silently).
        settings
            Authentication; None reads :func:`bus_settings_from_env` (``$CRYSTALBOX_BUS_CONFIG``).
        give_up
            When set while the router is still awaited, stop waiting.

        Raises
        ------
        BusConfigError
            If the settings or the endpoint are malformed.
        BusConnectError
            If Zenoh cannot open the session, or ``give_up`` was set first.
        """
        settings = bus_settings_from_env() if settings is None else settings
        config = client_config(connect, lease_ms=lease_ms, max_message_size=max_message_size, settings=settings)
        return cls(_open_client(config, connect, settings, give_up))

    @classmethod
    def router(cls, listen: str | Sequence[str] = DEFAULT_ROUTER_ENDPOINT, *,
               max_message_size: int = DEFAULT_MAX_MESSAGE_SIZE, settings: BusSettings | None = None,
               insecure: bool = False) -> Bus:
        """A router session listening on ``listen`` (no separate zenohd needed); the embedded router too.

        Every endpoint is checked before anything is opened (:func:`check_listen_endpoints`):
        a non-loopback endpoint without TLS is refused unless ``insecure`` (then warned
        about). Logs where it listens and with what security. ``settings`` None reads
        :func:`bus_settings_from_env`.

        Raises
        ------
        BusConfigError
            If the settings or an endpoint are malformed, or an endpoint is not loopback,
            has no TLS and ``insecure`` is False.
        BusConnectError
            If Zenoh cannot listen (e.g. the port is taken).
        """
        settings = bus_settings_from_env() if settings is None else settings
        endpoints = _endpoints(listen)
        check_listen_endpoints(endpoints, settings, insecure=insecure)
        config = router_config(endpoints, max_message_size=max_message_size, settings=settings)
        try:
            session = zenoh.open(config)
        except zenoh.ZError as error:
            raise BusConnectError(f"cannot start a router on {', '.join(endpoints)}: {error}") from error
        logger.info("router listening on %s (%s%s)", ", ".join(endpoints), settings.describe(),
                    f", settings {settings.source}" if settings.source else "")
        return cls(session, is_router=True)

    @property
    def session_id(self) -> str:
        """This session's Zenoh id (hex), as :attr:`ReplyOrigin.session` names repliers."""
        return str(self._session.zid())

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

    def request(self, key: str, payload: bytes, *, on_reply: Callable[[bytes, ReplyOrigin], None],
                on_done: Callable[[], None], timeout: float, cancel: Cancel | None = None) -> None:
        """Send one query; ``on_reply(bytes, origin)`` per reply, then ``on_done()`` exactly once.

        Both run on Zenoh's threads: record and return, never send from them. ``on_done``
        comes after the last reply, on timeout, on cancellation, or at once when nobody
        serves ``key``. An error reply is logged and not passed on. Every session whose
        queryable matches ``key`` gets the query (wildcard queryables too): ``origin``
        says on which key and from which session each reply came.
        """
        def on_answer(reply: zenoh.Reply) -> None:
            sample = reply.ok
            if sample is None:
                logger.debug("error reply on %s: %r", key, _payload(reply.err.payload))
                return
            on_reply(sample.payload.to_bytes(), ReplyOrigin(key=str(sample.key_expr), session=_replier(reply)))

        handler = zenoh.handlers.Callback(on_answer, on_done)
        self._session.get(
            key, handler, payload=payload, timeout=float(timeout),
            target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
            cancellation_token=None if cancel is None else cancel._token,
        )

    def token_holders(self, key: str, *, on_result: Callable[[frozenset[str] | None], None],
                      timeout: float = 5.0) -> None:
        """Ask the router(s) which sessions hold the liveliness token ``key``; ``on_result`` once, on Zenoh's thread.

        The answer is the router's own record (its admin space, ``@/<router>/router/token/<key>``,
        read-only on every router :func:`router_config` makes): the Zenoh ids of the
        client and peer sessions that declared the token, as the router saw them
        connect, and the other routers it learnt the token from (sessions behind them,
        which it does not name). Only replies from the routers asked count (a session
        could serve that key too).

        ``on_result`` gets the holders: the sessions named, and each other router the token
        is also held behind (so that a session here and another behind a second router
        are two holders, never one); a single id is always a session named by its router.
        ``on_result(None)`` when no router can name a session: no admin space (e.g. a
        zenohd without it), access control forbidding this session to read it, the token
        held only behind one other router, or already withdrawn.
        """
        routers = [self.session_id] if self._is_router else [str(z) for z in self._session.info.routers_zid()]
        if not routers:
            on_result(None)
            return
        sessions: set[str] = set()
        behind: set[str] = set()  # other routers the token is held behind
        answered: list[bool] = []
        remaining = [len(routers)]
        lock = threading.Lock()

        def on_answer(reply: zenoh.Reply) -> None:
            sample = reply.ok
            if sample is None or _replier(reply) not in routers:
                return
            try:
                listed = json.loads(sample.payload.to_bytes())
                named = [str(z) for z in listed.get("clients", []) + listed.get("peers", [])]
                # A router lists itself among "routers" when a session of its own holds the token.
                relays = [str(z) for z in listed.get("routers", []) if str(z) not in routers]
            except (ValueError, TypeError, AttributeError) as error:  # not the admin space we know
                logger.debug("token holders of %s: unreadable answer %r: %s", key, sample.payload.to_bytes()[:200],
                             error)
                return
            with lock:
                answered.append(True)
                sessions.update(named)
                behind.update(relays)

        def on_done() -> None:
            with lock:
                remaining[0] -= 1
                if remaining[0]:
                    return
                holders = frozenset(sessions | behind)
                result = holders if answered and (sessions or len(behind) > 1) else None
            on_result(result)

        for router in routers:
            self._session.get(f"@/{router}/router/token/{key}", zenoh.handlers.Callback(on_answer, on_done),
                              timeout=float(timeout), target=zenoh.QueryTarget.ALL,
                              consolidation=zenoh.ConsolidationMode.NONE)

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


def run_router(listen: str | Sequence[str] = DEFAULT_ROUTER_ENDPOINT, *, settings: BusSettings | None = None,
               stop: threading.Event | None = None, insecure: bool = False) -> None:
    """Run a standalone router on ``listen`` (one or more endpoints) until SIGTERM/SIGINT or ``stop``.

    ``crystalbox router --listen ENDPOINT [--listen ENDPOINT ...] [--insecure]``; the same
    :meth:`Bus.router` as the embedded router of ``crystalbox run``. Port 0 is not read
    back by Zenoh 1.10's Python API: pick one with :func:`free_tcp_endpoint` instead.
    ``settings`` None reads :func:`bus_settings_from_env`.

    Raises
    ------
    BusConfigError
        Before anything is opened, for a malformed endpoint or a non-loopback one without
        TLS unless ``insecure`` (:func:`check_listen_endpoints`).
    """
    stop = stop or threading.Event()
    endpoints = _endpoints(listen)
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    else:
        previous = {}
    try:
        with Bus.router(endpoints, settings=settings, insecure=insecure):
            while not stop.wait(timeout=0.5):  # wakes to let signal handlers run
                pass
        logger.info("router on %s stopped", ", ".join(endpoints))
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
