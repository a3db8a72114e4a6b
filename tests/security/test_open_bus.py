"""An open bus off loopback is refused: a router listens on a non-loopback endpoint only with TLS,
or when told ``insecure`` (issue 15, item 16).

Nothing here binds an address other than 127.0.0.1: the refusal happens before Zenoh is
asked to listen, which the tests prove by holding the port on loopback themselves (a
router that tried to bind ``0.0.0.0:PORT`` or ``[::]:PORT`` would fail with a
:class:`BusConnectError` instead); the positive controls are a loopback router without
TLS, which opens and serves, and the check accepting the same endpoints with TLS or
with ``insecure``.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from crystalbox.io.bus import (
    OPEN_BUS,
    Bus,
    BusConfigError,
    BusSettings,
    TlsSettings,
    check_listen_endpoints,
    free_tcp_endpoint,
    run_router,
)

REFUSAL = r"refusing to listen on .* without TLS.*--bus-config deploy/bus/router.toml.*--insecure"


@pytest.fixture
def held_port() -> Iterator[int]:
    """A loopback port this test listens on: any attempt to bind it on the wildcard address fails."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        yield holder.getsockname()[1]


def tls_settings(tmp_path: Path) -> BusSettings:
    """TLS settings for the check alone (it reads no file): the protocol rule is what is checked."""
    files = {}
    for name in ("ca.pem", "router.pem", "router.key"):
        files[name] = tmp_path / name
        files[name].write_text("not read by the endpoint check\n")
    return BusSettings(tls=TlsSettings(ca=files["ca.pem"], certificate=files["router.pem"],
                                       private_key=files["router.key"]))


@pytest.mark.parametrize("host", ["0.0.0.0", "[::]", "10.77.0.1", "head.example"])
def test_a_router_refuses_a_non_loopback_endpoint_without_tls_before_listening(host: str, held_port: int,
                                                                              log_event) -> None:
    endpoint = f"tcp/{host}:{held_port}"
    with log_event("crystalbox.io.bus", "router listening") as opened:
        with pytest.raises(BusConfigError, match=REFUSAL):
            Bus.router(endpoint, settings=OPEN_BUS)
        # Also when listed beside a loopback endpoint: one open endpoint is one too many.
        with pytest.raises(BusConfigError, match=REFUSAL):
            Bus.router([f"tcp/127.0.0.1:{held_port}", endpoint], settings=OPEN_BUS)
        # With a users file the traffic is still in clear: refused the same.
        with pytest.raises(BusConfigError, match=REFUSAL):
            Bus.router(endpoint, settings=BusSettings(users_file=Path(__file__)))
    assert not opened.messages, "a session was opened"


def test_the_standalone_router_refuses_it_too(held_port: int) -> None:
    stop = threading.Event()
    stop.set()  # were it to open, it would close again at once
    with pytest.raises(BusConfigError, match=REFUSAL):
        run_router(f"tcp/0.0.0.0:{held_port}", settings=OPEN_BUS, stop=stop)


def test_tls_or_insecure_lets_the_same_endpoints_through(tmp_path: Path, log_event) -> None:
    public = ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/10.77.0.1:7447"]
    with log_event("crystalbox.io.bus", "without TLS (--insecure)") as warned:
        checked = check_listen_endpoints(public, OPEN_BUS, insecure=True)
    assert [e.text for e in checked] == public
    assert [m.split()[3] for m in warned.messages] == public  # one warning per open endpoint
    assert all("anyone who reaches it can join" in m for m in warned.messages)
    tls = tls_settings(tmp_path)
    with log_event("crystalbox.io.bus", "without TLS") as unwarned:
        assert len(check_listen_endpoints([e.replace("tcp/", "tls/") for e in public], tls)) == 3
    assert unwarned.messages == []
    # Loopback needs neither (the default endpoint, IPv6 loopback, localhost).
    assert len(check_listen_endpoints(["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:7447"],
                                      OPEN_BUS)) == 3


def test_a_loopback_router_without_tls_opens_and_serves() -> None:
    endpoint = free_tcp_endpoint()
    with Bus.router(endpoint, settings=OPEN_BUS) as router, Bus.client(endpoint, settings=OPEN_BUS) as client:
        served = router.serve("crystalbox/open-bus-probe", lambda payload: b"pong:" + (payload or b""))
        assert client.fetch("crystalbox/open-bus-probe", payload=b"ping", timeout=10) == [b"pong:ping"]
        served.close()
