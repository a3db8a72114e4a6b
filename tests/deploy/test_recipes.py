"""The recipes in ``deploy/`` are usable as shipped: settings files load, Zenoh accepts them,
sessions configured by them admit each other, and the zenohd configuration matches.

The bus settings files name ``certs/...`` next to themselves; each test copies
``deploy/bus`` into a temporary directory and makes those certificates there with
``deploy/make-certs.sh`` (the files' own instructions).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
from pathlib import Path

import pytest
import zenoh

from crystalbox.io.bus import Bus, BusConnectError, free_tcp_endpoint, load_bus_settings, router_config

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
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_shell_recipes_parse() -> None:
    for script in ("make-certs.sh", "multihost-test.sh", "slurm/crystalbox-run.sbatch"):
        done = subprocess.run(["bash", "-n", str(DEPLOY / script)], capture_output=True, text=True)
        assert done.returncode == 0, f"{script}: {done.stderr}"
