"""Bus security on loopback: user/password, mutual TLS and access control keep strangers out.

Real router sessions (in this process, as in ``crystalbox run``) and real worker processes
(``crystalbox worker --evaluator noop``) on 127.0.0.1. Every refusal is paired
with a positive control: the same command with the right credentials does join, so a
refusal cannot pass because nothing works at all.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from crystalbox.io.bus import (
    BUS_CONFIG_ENV,
    Bus,
    BusConfigError,
    BusConnectError,
    BusSettings,
    bus_settings_from_env,
    free_tcp_endpoint,
    load_bus_settings,
    parse_endpoint,
)
from crystalbox.corpus import random_laws
from crystalbox.io.dispatch import Dispatcher
from crystalbox.io.keys import eval_key, worker_token_key, workers_selector
from crystalbox.io.processes import start_crystalbox, stop_processes
from crystalbox.io.protocol import Candidate, EvaluationRequest, EvaluationResult, decode_message, problem_hash

ROOT = Path(__file__).resolve().parents[2]
JOIN_TIMEOUT = 60.0  # a noop worker joins within seconds; with two shared cores under load, tens of seconds
REFUSED_GRACE = 3.0  # after the control has joined, how long a refused session is given to sneak in
BATCH_TIMEOUT = 30.0
USERS = {"coordinator": "c-secret", "worker": "w-secret"}


# ------------------------------------------------------------------------------ helpers


def write_settings(path: Path, **sections: dict) -> Path:
    """A bus settings file with the given TOML sections (strings and lists of strings only)."""
    lines = []
    for section, table in sections.items():
        lines.append(f"[{section}]")
        for key, value in table.items():
            # A JSON string or array of strings is a valid TOML value.
            lines.append(f"{key} = {json.dumps(value if isinstance(value, list) else str(value))}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """deploy/make-certs.sh's CA and certificates, plus a worker certificate from another CA."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: deploy/make-certs.sh cannot make the test certificates")
    out = tmp_path_factory.mktemp("certs")
    subprocess.run(["bash", str(ROOT / "deploy" / "make-certs.sh"), str(out / "ca")], check=True,
                   capture_output=True)
    subprocess.run(["bash", str(ROOT / "deploy" / "make-certs.sh"), str(out / "other"), "worker:crystalbox-worker"],
                   check=True, capture_output=True, env={"CA_CN": "some other CA", "PATH": "/usr/bin:/bin"})
    return out


@pytest.fixture
def users_file(tmp_path: Path) -> Path:
    path = tmp_path / "users.txt"
    path.write_text("".join(f"{user}:{password}\n" for user, password in USERS.items()), encoding="utf-8")
    return path


class Workers:
    """``crystalbox worker`` processes with a given settings file; all stopped at teardown."""

    def __init__(self, endpoint: str, log_dir: Path) -> None:
        self.endpoint = endpoint
        self.log_dir = log_dir
        self.started: list[subprocess.Popen] = []

    def start(self, worker_id: str, settings_file: Path | None) -> subprocess.Popen:
        process = start_crystalbox(
            ["--bus-config", "" if settings_file is None else str(settings_file), "worker", "--connect",
             self.endpoint, "--worker-id", worker_id, "--evaluator", "noop"],
            log=self.log_dir / f"{worker_id}.log")
        self.started.append(process)
        return process

    def log(self, worker_id: str) -> str:
        return (self.log_dir / f"{worker_id}.log").read_text(errors="replace")

    def stop(self) -> None:
        stop_processes(self.started, 10.0)


@pytest.fixture
def workers(tmp_path: Path) -> Iterator[Callable[[str], Workers]]:
    made: list[Workers] = []

    def make(endpoint: str) -> Workers:
        made.append(Workers(endpoint, tmp_path))
        return made[-1]

    try:
        yield make
    finally:
        for group in made:
            group.stop()


def refused_connect(endpoint: str, settings: BusSettings, seconds: float = 2.0) -> BusConnectError:
    """Try to open a client for ``seconds``; the error it ends with (the test fails if it connects)."""
    give_up = threading.Event()
    timer = threading.Timer(seconds, give_up.set)
    timer.start()
    try:
        with pytest.raises(BusConnectError) as caught:
            Bus.client(endpoint, settings=settings, give_up=give_up).close()
    finally:
        timer.cancel()
    return caught.value


def assert_admission(dispatcher: Dispatcher, good: str, refused: list[str], processes: dict[str, subprocess.Popen],
                     laws: list) -> None:
    """``good`` joins and evaluates the whole batch; none of ``refused`` ever appears, and they still wait."""
    assert dispatcher.wait_for(lambda live: good in live, JOIN_TIMEOUT), f"the control worker {good} never joined"
    outcomes = dispatcher.evaluate_outcomes(laws, timeout=BATCH_TIMEOUT)
    assert {o.worker for o in outcomes} == {good}
    assert not dispatcher.wait_for(lambda live: bool(live & set(refused)), REFUSED_GRACE)
    for name in refused:
        assert processes[name].poll() is None, f"{name} exited instead of waiting for an admitting router"


# ------------------------------------------------------------------------------ settings files


def test_settings_file_errors_name_the_key(tmp_path: Path, users_file: Path) -> None:
    with pytest.raises(BusConfigError, match=r"unknown key in \[auth\].*'usr'.*did you mean 'user'"):
        load_bus_settings(write_settings(tmp_path / "a.toml", auth={"usr": "worker", "password": "x"}))
    with pytest.raises(BusConfigError, match=r"unknown section.*'tsl'.*did you mean 'tls'"):
        load_bus_settings(write_settings(tmp_path / "b.toml", tsl={"ca": "ca.pem"}))
    with pytest.raises(BusConfigError, match="auth.user and auth.password go together"):
        load_bus_settings(write_settings(tmp_path / "c.toml", auth={"user": "worker"}))
    with pytest.raises(BusConfigError, match=r"tls.ca = 'nowhere.pem': no such file"):
        load_bus_settings(write_settings(tmp_path / "d.toml", tls={"ca": "nowhere.pem", "certificate": "x",
                                                                   "private_key": "y"}))
    with pytest.raises(BusConfigError, match=r"\[tls\] needs tls.certificate, tls.private_key"):
        load_bus_settings(write_settings(tmp_path / "e.toml", tls={"ca": str(users_file)}))
    with pytest.raises(BusConfigError, match=r"\[access_control\] needs \[tls\] or \[auth\] users_file"):
        load_bus_settings(write_settings(tmp_path / "f.toml", access_control={"worker_usernames": ["w"],
                                                                              "coordinator_usernames": ["c"]}))
    with pytest.raises(BusConfigError, match="needs cert_common_names or usernames"):
        load_bus_settings(write_settings(tmp_path / "g.toml", auth={"users_file": str(users_file)},
                                         access_control={"worker_usernames": ["w"]}))
    # A worker identity owns the ids <identity> and <identity>.*: no '.', and never a coordinator's name too.
    with pytest.raises(BusConfigError, match=r"worker_usernames: 'node.7' cannot own worker ids"):
        load_bus_settings(write_settings(tmp_path / "i.toml", auth={"users_file": str(users_file)},
                                         access_control={"worker_usernames": ["node.7"],
                                                         "coordinator_usernames": ["c"]}))
    with pytest.raises(BusConfigError, match=r"'boss' listed both as coordinator_usernames and worker_usernames"):
        load_bus_settings(write_settings(tmp_path / "j.toml", auth={"users_file": str(users_file)},
                                         access_control={"worker_usernames": ["w", "boss"],
                                                         "coordinator_usernames": ["boss"]}))
    (tmp_path / "h.toml").write_text("[auth\nuser = 1\n")
    with pytest.raises(BusConfigError, match="h.toml"):
        load_bus_settings(tmp_path / "h.toml")
    # Relative paths are the file's neighbours; the environment variable is the one switch.
    settings_file = write_settings(tmp_path / "ok.toml", auth={"users_file": users_file.name})
    settings = load_bus_settings(settings_file)
    assert settings.users_file == users_file.resolve()
    assert bus_settings_from_env({BUS_CONFIG_ENV: str(settings_file)}) == settings
    assert bus_settings_from_env({}) == BusSettings()


def test_a_worker_identity_owns_its_ids_and_no_other_identitys() -> None:
    from crystalbox.errors import ProtocolError
    from crystalbox.io.keys import is_owned_by, owned_worker_ids, worker_id_of

    assert worker_id_of("node7", "host-12-ab") == "node7.host-12-ab"
    assert is_owned_by("node7", "node7") and is_owned_by("node7.host-12-ab", "node7")
    assert not is_owned_by("node70.x", "node7") and not is_owned_by("node7x", "node7")
    assert owned_worker_ids("node7") == ("node7", "node7.$*")
    with pytest.raises(ProtocolError, match="no '.'"):
        worker_id_of("node.7", "x")


def test_endpoints_must_agree_with_tls(certs: Path) -> None:
    tls = load_bus_settings(write_settings(certs / "tls.toml", tls={
        "ca": "ca/ca.pem", "certificate": "ca/worker.pem", "private_key": "ca/worker.key"}))
    with pytest.raises(BusConfigError, match="use tls/127.0.0.1:7447"):
        Bus.client("tcp/127.0.0.1:7447", settings=tls)
    with pytest.raises(BusConfigError, match="needs a \\[tls\\] section"):
        Bus.router("tls/127.0.0.1:7447", settings=BusSettings())
    with pytest.raises(BusConfigError, match="expected tcp/HOST:PORT"):
        parse_endpoint("udp/127.0.0.1:7447")
    assert parse_endpoint("tls/[::1]:7447").loopback and not parse_endpoint("tcp/0.0.0.0:7447").loopback


# A non-loopback endpoint without TLS is refused unless --insecure: tests/security/test_open_bus.py.


# ------------------------------------------------------------------------------ user/password


@pytest.mark.slow
def test_usrpwd_keeps_unauthenticated_sessions_from_tasks(tmp_path: Path, users_file: Path, short_problem,
                                                         workers) -> None:
    endpoint = free_tcp_endpoint()
    router = BusSettings(users_file=users_file)
    files = {
        "w-good": write_settings(tmp_path / "good.toml", auth={"user": "worker", "password": USERS["worker"]}),
        "w-wrong-password": write_settings(tmp_path / "wrong.toml", auth={"user": "worker", "password": "guess"}),
        "w-unknown-user": write_settings(tmp_path / "unknown.toml", auth={"user": "mallory", "password": "x"}),
        "w-no-credentials": None,
    }
    laws = random_laws(short_problem.primitives, 40, seed=7)
    with Bus.router(endpoint, settings=router) as bus, Dispatcher(bus, short_problem) as dispatcher:
        group = workers(endpoint)
        processes = {name: group.start(name, path) for name, path in files.items()}
        assert_admission(dispatcher, "w-good", [n for n in files if n != "w-good"], processes, laws)
        # Without a session nothing can be served or answered: opening one fails outright.
        for name in ("w-wrong-password", "w-unknown-user"):
            refused_connect(endpoint, load_bus_settings(files[name]))
        refused_connect(endpoint, BusSettings())
    assert "still connecting" not in group.log("w-good")


# ------------------------------------------------------------------------------ mutual TLS


@pytest.mark.slow
def test_mtls_refuses_a_certificate_of_another_ca(certs: Path, tmp_path: Path, short_problem, workers) -> None:
    endpoint = free_tcp_endpoint().replace("tcp/", "tls/")
    router = load_bus_settings(write_settings(tmp_path / "router.toml", tls={
        "ca": str(certs / "ca/ca.pem"), "certificate": str(certs / "ca/router.pem"),
        "private_key": str(certs / "ca/router.key")}))
    good = write_settings(tmp_path / "good.toml", tls={
        "ca": str(certs / "ca/ca.pem"), "certificate": str(certs / "ca/worker.pem"),
        "private_key": str(certs / "ca/worker.key")})
    # Trusts the right CA, but presents a certificate (same CN) that another CA signed.
    foreign = write_settings(tmp_path / "foreign.toml", tls={
        "ca": str(certs / "ca/ca.pem"), "certificate": str(certs / "other/worker.pem"),
        "private_key": str(certs / "other/worker.key")})
    laws = random_laws(short_problem.primitives, 40, seed=8)
    with Bus.router(endpoint, settings=router) as bus, Dispatcher(bus, short_problem) as dispatcher:
        group = workers(endpoint)
        processes = {"w-good": group.start("w-good", good), "w-foreign": group.start("w-foreign", foreign)}
        assert_admission(dispatcher, "w-good", ["w-foreign"], processes, laws)
        refused_connect(endpoint, load_bus_settings(foreign))


# ------------------------------------------------------------------------------ access control


def _acl_files(kind: str, certs: Path, tmp_path: Path, users_file: Path) -> dict[str, Path]:
    """Settings files of the router, a coordinator and a worker, by certificate names or by user names."""
    if kind == "tls":
        def tls(name: str) -> dict:
            return {"ca": str(certs / "ca/ca.pem"), "certificate": str(certs / f"ca/{name}.pem"),
                    "private_key": str(certs / f"ca/{name}.key")}

        access = {"coordinator_cert_common_names": ["crystalbox-coordinator"],
                  "worker_cert_common_names": ["crystalbox-worker"]}
        return {"router": write_settings(tmp_path / "router.toml", tls=tls("router"), access_control=access),
                "coordinator": write_settings(tmp_path / "coordinator.toml", tls=tls("coordinator")),
                "worker": write_settings(tmp_path / "worker.toml", tls=tls("worker"))}
    access = {"coordinator_usernames": ["coordinator"], "worker_usernames": ["worker"]}
    return {"router": write_settings(tmp_path / "router.toml", auth={"users_file": str(users_file)},
                                     access_control=access),
            "coordinator": write_settings(tmp_path / "coordinator.toml",
                                          auth={"user": "coordinator", "password": USERS["coordinator"]}),
            "worker": write_settings(tmp_path / "worker.toml", auth={"user": "worker", "password": USERS["worker"]})}


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["usrpwd", "tls"])
def test_acl_only_coordinators_query_evaluation_keys(kind: str, certs: Path, tmp_path: Path, users_file: Path,
                                                     short_problem, workers) -> None:
    files = _acl_files(kind, certs, tmp_path, users_file)
    # A worker identity (its user name, or with certificate names only its CN) serves only the ids it owns.
    worker = "crystalbox-worker.w-acl" if kind == "tls" else "worker.w-acl"
    protocol = "tls/" if kind == "tls" else "tcp/"
    endpoint = free_tcp_endpoint().replace("tcp/", protocol)
    settings = {role: load_bus_settings(path) for role, path in files.items()}
    laws = random_laws(short_problem.primitives, 30, seed=9)
    request = EvaluationRequest(request_id=1, problem_hash=problem_hash(short_problem),
                                candidates=tuple(Candidate.of(i, law) for i, law in enumerate(laws[:3])))
    with Bus.router(endpoint, settings=settings["router"]) as router, \
            Bus.client(endpoint, settings=settings["coordinator"]) as coordinator, \
            Bus.client(endpoint, settings=settings["worker"]) as intruder, \
            Dispatcher(coordinator, short_problem) as dispatcher:
        group = workers(endpoint)
        group.start(worker, files["worker"])
        # The coordinator (a client, as with a standalone router) sees the worker and gets results.
        assert dispatcher.wait_for(lambda live: worker in live, JOIN_TIMEOUT), "the worker never joined"
        assert {o.worker for o in dispatcher.evaluate_outcomes(laws, timeout=BATCH_TIMEOUT)} == {worker}
        # ... from the session the router says holds the worker's token (coordinators may read that).
        assert dispatcher.worker_session(worker) is not None
        answers = coordinator.fetch(eval_key(worker), payload=request.to_bytes(), timeout=10)
        assert len(answers) == 1
        result = decode_message(answers[0], expect=(EvaluationResult,))
        assert [r.task_id for r in result.results] == [0, 1, 2]
        # A session authenticated as a worker asks the same worker the same thing: nothing
        # reaches it, and it does not see which workers exist either.
        assert intruder.fetch(eval_key(worker), payload=request.to_bytes(), timeout=3) == []
        seen: list[str] = []
        watcher = intruder.watch_tokens(workers_selector(), seen.append, lambda _key: None)
        assert not dispatcher.wait_for(lambda _live: bool(seen), 1.0)
        watcher.close()
        assert seen == []
        holders: list = []
        answered = threading.Event()
        intruder.token_holders(worker_token_key(worker), on_result=lambda h: (holders.append(h), answered.set()),
                               timeout=3)
        assert answered.wait(timeout=10)
        assert holders == [None]  # nor which session holds a token
        # The embedded router's own session (``crystalbox run``) is not filtered.
        with Dispatcher(router, short_problem) as embedded:
            assert embedded.wait_for(lambda live: worker in live, JOIN_TIMEOUT)
            assert {o.worker for o in embedded.evaluate_outcomes(laws[:10], timeout=BATCH_TIMEOUT)} == {worker}
            assert embedded.worker_session(worker) == dispatcher.worker_session(worker)
    assert "refusing" not in group.log(worker)


def test_zenoh_accepts_every_key_of_a_full_configuration(certs: Path, users_file: Path) -> None:
    # Zenoh 1.10 rejects unknown keys and fields on insert (``unknown field``), so building
    # these configurations checks every key against the installed schema; reading back
    # checks that the values landed where Zenoh looks for them.
    from crystalbox.io.bus import client_config, router_config

    settings = load_bus_settings(write_settings(certs / "full.toml", tls={
        "ca": "ca/ca.pem", "certificate": "ca/router.pem", "private_key": "ca/router.key"},
        auth={"user": "coordinator", "password": "pw", "users_file": str(users_file)},
        access_control={"coordinator_cert_common_names": ["crystalbox-coordinator"],
                        "worker_usernames": ["worker"]}))
    router = router_config(["tls/127.0.0.1:7447", "tls/10.77.0.1:7447"], settings=settings)
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447", "tls/10.77.0.1:7447"]
    tls = json.loads(router.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == str(certs / "ca/ca.pem")
    assert json.loads(router.get_json("transport/auth/usrpwd/dictionary_file")) == str(users_file)
    acl = json.loads(router.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["crystalbox-coordinators"]["cert_common_names"] == ["crystalbox-coordinator"]
    assert subjects["worker worker"]["usernames"] == ["worker"]  # one subject per worker identity
    assert json.loads(router.get_json("adminspace")) == {"enabled": True, "permissions": {"read": True,
                                                                                         "write": False}}
    client = client_config("tls/127.0.0.1:7447", lease_ms=2500, settings=settings)
    assert json.loads(client.get_json("transport/auth/usrpwd/user")) == "coordinator"
    assert json.loads(client.get_json("transport/link/tx/lease")) == 2500
    assert json.loads(client.get_json("connect/timeout_ms")) == -1


def test_a_client_waits_for_a_late_router_and_says_so(monkeypatch, log_event) -> None:
    import crystalbox.io.bus as bus_module

    monkeypatch.setattr(bus_module, "CONNECT_WARNING_PERIOD", 0.3)
    endpoint = free_tcp_endpoint()
    opened: dict = {}

    def open_client() -> None:
        opened["bus"] = Bus.client(endpoint, settings=BusSettings())

    with log_event("crystalbox.io.bus", "still connecting") as waiting:
        thread = threading.Thread(target=open_client, daemon=True)
        thread.start()
        assert waiting.event.wait(timeout=10), "no 'still connecting' warning while the router was down"
        assert "bus" not in opened
        with Bus.router(endpoint, settings=BusSettings()):
            thread.join(timeout=15)  # connect/retry backs off to 2 s at most
            assert not thread.is_alive(), "the client did not connect once the router was up"
            opened["bus"].close()
    assert endpoint in waiting.messages[0] and "no TLS, no authentication" in waiting.messages[0]


@pytest.mark.slow
def test_workers_with_default_ids_join_a_router_with_access_control(certs: Path, tmp_path: Path, users_file: Path,
                                                                    short_problem) -> None:
    """``crystalbox worker --procs 2`` with credentials and no ``--worker-id`` (systemd, Slurm,
    the README) takes ids its user owns, ``worker.<host>-<pid>-<random>``, and gets work."""
    files = _acl_files("usrpwd", certs, tmp_path, users_file)
    endpoint = free_tcp_endpoint()
    settings = {role: load_bus_settings(path) for role, path in files.items()}
    laws = random_laws(short_problem.primitives, 20, seed=10)
    with Bus.router(endpoint, settings=settings["router"]), \
            Bus.client(endpoint, settings=settings["coordinator"]) as coordinator, \
            Dispatcher(coordinator, short_problem) as dispatcher:
        host = start_crystalbox(["--bus-config", str(files["worker"]), "worker", "--connect", endpoint,
                                 "--procs", "2", "--evaluator", "noop"], log=tmp_path / "host.log")
        try:
            assert dispatcher.wait_for(lambda live: len(live) >= 2, JOIN_TIMEOUT), \
                f"default-id workers never joined: {(tmp_path / 'host.log').read_text(errors='replace')[-2000:]}"
            assert all(worker.startswith("worker.") for worker in dispatcher.workers())
            served = {o.worker for o in dispatcher.evaluate_outcomes(laws, timeout=BATCH_TIMEOUT)}
            assert served <= dispatcher.workers() and served
        finally:
            stop_processes([host], 10.0)
