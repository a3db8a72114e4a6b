"""The recipes in ``deploy/`` are usable as shipped: settings files load, Zenoh accepts them,
sessions configured by them admit each other, the zenohd configuration matches, and the
container recipe runs its bus over TLS with files that admit each other.

The bus settings files name ``certs/...`` next to themselves; each test copies
``deploy/bus`` into a temporary directory and makes those certificates there with
``deploy/make-certs.sh`` (the files' own instructions). The compose recipe is checked
without a container engine: its mounts are laid out in a temporary directory as each
container would see them, its certificates made by ``deploy/container/make-compose-certs.sh``,
and its coordinator's and workers' settings used on loopback.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import threading
from pathlib import Path

import pytest
import zenoh

from crystalbox.io.bus import (
    ADMIN_SPACE,
    Bus,
    BusConnectError,
    check_listen_endpoints,
    free_tcp_endpoint,
    load_bus_settings,
    router_config,
)
from crystalbox.config import load_config
from crystalbox.io.dispatch import Dispatcher
from crystalbox.io.keys import eval_key, is_owned_by, worker_token_key

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
CONNECT_TIMEOUT = 20.0


@pytest.fixture(scope="module")
def bus_dir(tmp_path_factory) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: deploy/make-certs.sh cannot make the recipes' certificates")
    target = tmp_path_factory.mktemp("deploy") / "bus"
    shutil.copytree(DEPLOY / "bus", target)
    subprocess.run(["bash", str(DEPLOY / "make-certs.sh"), str(target / "certs")], check=True, capture_output=True)
    return target


def connect(endpoint: str, settings) -> bool:
    """True if a client with ``settings`` gets a session within CONNECT_TIMEOUT s."""
    give_up = threading.Event()
    timer = threading.Timer(CONNECT_TIMEOUT, give_up.set)
    timer.start()
    try:
        Bus.client(endpoint, settings=settings, give_up=give_up).close()
        return True
    except BusConnectError:
        return False
    finally:
        timer.cancel()


def test_every_settings_file_loads_and_zenoh_accepts_it(bus_dir: Path) -> None:
    names = sorted(p.name for p in bus_dir.glob("*.toml"))
    assert names == ["coordinator-usrpwd.toml", "coordinator.toml", "router-usrpwd.toml", "router.toml",
                     "worker-usrpwd.toml", "worker.toml"]
    for name in names:
        settings = load_bus_settings(bus_dir / name)
        protocol = "tls" if settings.tls is not None else "tcp"
        router_config(f"{protocol}/127.0.0.1:7447", settings=settings)  # Zenoh rejects unknown keys here
    users = dict(line.split(":", 1) for line in (bus_dir / "users.txt").read_text().split())
    for name in ("worker.toml", "worker-usrpwd.toml", "coordinator.toml", "coordinator-usrpwd.toml"):
        credentials = load_bus_settings(bus_dir / name).credentials
        assert users[credentials.user] == credentials.password, f"{name} does not match users.txt"
    # Each shipped worker logs in as a worker identity of its router's access rules.
    for router, worker in (("router.toml", "worker.toml"), ("router-usrpwd.toml", "worker-usrpwd.toml")):
        identities = load_bus_settings(bus_dir / router).access_control.worker_identities
        assert load_bus_settings(bus_dir / worker).worker_identity in identities, f"{worker} is no worker of {router}"


@pytest.mark.parametrize(("router", "clients"), [
    ("router.toml", ["worker.toml", "coordinator.toml"]),
    ("router-usrpwd.toml", ["worker-usrpwd.toml", "coordinator-usrpwd.toml"]),
])
def test_shipped_clients_are_admitted_and_strangers_are_not(bus_dir: Path, router: str, clients: list[str]) -> None:
    router_settings = load_bus_settings(bus_dir / router)
    protocol = "tls" if router_settings.tls is not None else "tcp"
    endpoint = free_tcp_endpoint().replace("tcp/", f"{protocol}/")
    (bus_dir / "stranger.toml").write_text('[auth]\nuser = "worker"\npassword = "not-the-password"\n'
                                           if protocol == "tcp" else
                                           '[tls]\nca = "certs/ca.pem"\ncertificate = "certs/worker.pem"\n'
                                           'private_key = "certs/worker.key"\n')
    with Bus.router(endpoint, settings=router_settings):
        for client in clients:
            assert connect(endpoint, load_bus_settings(bus_dir / client)), f"{client} was refused by {router}"
        # A wrong password, or (TLS) the right certificate without the password.
        give_up = threading.Event()
        threading.Timer(2.0, give_up.set).start()
        with pytest.raises(BusConnectError):
            Bus.client(endpoint, settings=load_bus_settings(bus_dir / "stranger.toml"), give_up=give_up)


def test_zenohd_configuration_matches_the_generated_access_control(bus_dir: Path) -> None:
    config = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5"))
    shipped = json.loads(config.get_json("access_control"))
    generated = json.loads(router_config("tls/127.0.0.1:7447", settings=load_bus_settings(bus_dir / "router.toml"))
                           .get_json("access_control"))
    assert shipped == generated
    assert json.loads(config.get_json("adminspace")) == ADMIN_SPACE  # where coordinators read token holders
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_shell_recipes_parse() -> None:
    for script in ("make-certs.sh", "multihost-test.sh", "slurm/crystalbox-run.sbatch",
                   "container/make-compose-certs.sh"):
        done = subprocess.run(["bash", "-n", str(DEPLOY / script)], capture_output=True, text=True)
        assert done.returncode == 0, f"{script}: {done.stderr}"


# ------------------------------------------------------------------------------ the compose recipe


def compose_services(text: str) -> dict[str, dict]:
    """What each service of compose.yaml mounts (target -> source, relative to the file) and runs.

    A reader of this one file's plain layout (no YAML library in the project): two-space
    service names under ``services:``, ``- SOURCE:TARGET:ro`` volumes, ``- source:`` /
    ``target:`` secret pairs, and the top-level ``secrets:`` files.
    """
    services_text, _, secrets_text = text.partition("\nsecrets:\n")
    files = dict(re.findall(r"(?m)^  (\S+):\n    file: (\S+)$", secrets_text))
    services = {}
    for name, body in re.findall(r"(?ms)^  (\w+):\n(.*?)(?=^  \w+:\n|\Z)", services_text.split("services:\n", 1)[1]):
        mounts = {target: source for source, target in re.findall(r"(?m)^      - (\.\./[^:\s]+):(/[^:\s]+):ro$", body)}
        for source, target in re.findall(r"(?m)^      - source: (\S+)\n        target: (\S+)$", body):
            mounts[target] = files[source]
        services[name] = {"mounts": mounts, "body": body}
    return services


def test_the_compose_recipe_runs_its_bus_over_tls_with_files_that_admit_each_other(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: make-compose-certs.sh cannot make the recipe's certificates")
    compose = DEPLOY / "container" / "compose.yaml"
    text = compose.read_text()
    assert "tcp/" not in text, "the compose recipe names an open (tcp/) endpoint"
    services = compose_services(text)
    assert set(services) == {"coordinator", "worker"}
    listen = re.search(r'"--listen", "(\S+)"', services["coordinator"]["body"]).group(1)
    joins = re.search(r"--connect (\S+)", services["worker"]["body"]).group(1)
    assert listen == "tls/0.0.0.0:7447" and joins == "tls/coordinator:7447"
    worker_id = re.search(r'--worker-id \\"(\S+?)\$\$\(hostname\)', services["worker"]["body"]).group(1) + "c0ffee"

    certs = tmp_path / "certs"
    subprocess.run(["bash", str(DEPLOY / "container" / "make-compose-certs.sh"), str(certs)], check=True,
                   capture_output=True)
    sans = subprocess.run(["openssl", "x509", "-in", str(certs / "coordinator.pem"), "-noout", "-ext",
                           "subjectAltName"], check=True, capture_output=True, text=True).stdout
    assert "DNS:coordinator" in sans  # the name the workers connect to and check
    roots = {}
    for name, service in services.items():
        root = roots[name] = tmp_path / name
        for target, source in service["mounts"].items():
            origin = certs / source.removeprefix("certs/") if source.startswith("certs/") else \
                (DEPLOY / "container" / source).resolve()
            assert origin.is_file(), f"{name} mounts {source}, which the recipe does not make"
            (root / target.lstrip("/")).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(origin, root / target.lstrip("/"))
    # Each container gets its own key only, and the CA's key goes nowhere.
    assert not any(source.endswith("ca.key") for s in services.values() for source in s["mounts"].values())
    assert not any("coordinator.key" in source for source in services["worker"]["mounts"].values())
    assert not any("worker.key" in source for source in services["coordinator"]["mounts"].values())

    router = load_bus_settings(roots["coordinator"] / "etc/crystalbox/router.toml")
    worker = load_bus_settings(roots["worker"] / "etc/crystalbox/worker.toml")
    assert router.tls is not None and worker.tls is not None
    check_listen_endpoints([listen], router)  # accepted without --insecure: TLS
    assert is_owned_by(worker_id, worker.worker_identity)
    # On loopback: the worker container's session joins the coordinator's router and may
    # serve the id the recipe gives it; the router names its session.
    endpoint = free_tcp_endpoint().replace("tcp/", "tls/")
    problem = load_config(ROOT / "examples" / "sync.toml").problem
    with Bus.router(endpoint, settings=router) as bus, Dispatcher(bus, problem) as dispatcher:
        assert connect(endpoint, worker), "the compose worker's settings were refused"
        with Bus.client(endpoint, settings=worker) as session:
            served = session.serve(eval_key(worker_id), lambda _payload: b"served")
            token = session.declare_token(worker_token_key(worker_id))
            assert dispatcher.wait_for(lambda live: worker_id in live, CONNECT_TIMEOUT)
            assert bus.fetch(eval_key(worker_id), timeout=10) == [b"served"]
            holders: list = []
            answered = threading.Event()
            bus.token_holders(worker_token_key(worker_id), on_result=lambda h: (holders.append(h), answered.set()))
            assert answered.wait(timeout=10) and holders == [frozenset({session.session_id})]
            token.close()
            served.close()
