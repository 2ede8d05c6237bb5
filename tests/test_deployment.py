"""docker-compose.yml and the Dockerfile agree with each other and with the CLI, and the same
topology runs here: `ffcomp router` in place of zenohd, two real servers sharing the fleet and
the fleet demo as Zenoh clients of it. (No image can be pulled or built on these machines; this is what can be checked.)"""
from __future__ import annotations

import json
import re
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import yaml

from conftest import REPO, free_port, stop_process, wait_listening
from ffcomp.cli import COMMANDS
from ffcomp.clients import CompensationClient
from ffcomp.service.ownership import owner_of

COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
DOCKERFILE = (REPO / "Dockerfile").read_text()
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
SERVERS = ("ffcomp-a", "ffcomp-b")


def _dockerfile_cmd() -> list[str]:
    return json.loads(re.search(r"^CMD (\[.*\])$", DOCKERFILE, re.M).group(1))


def test_compose_services_ports_and_images() -> None:
    services = COMPOSE["services"]
    assert set(services) == {"zenohd", "ffcomp-a", "ffcomp-b", "fleet-demo"}
    router = services["zenohd"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert set(router["ports"]) == {"7447:7447/tcp", "127.0.0.1:8000:8000/tcp"}  # REST: loopback only
    cmd = router["command"]
    assert "--no-multicast-scouting" in cmd and cmd[cmd.index("--rest-http-port") + 1] == "8000"
    assert cmd[cmd.index("--listen") + 1].endswith(":7447")
    for name in SERVERS + ("fleet-demo",):
        s = services[name]
        assert s["build"] == "."
        c = s["command"]
        assert c[c.index("--mode") + 1] == "client" and c[c.index("--connect") + 1] == "tcp/zenohd:7447"
    # the servers share one fleet: same prefix (the default), their own stable ids and data volumes
    ids = [services[n]["command"][services[n]["command"].index("--server-id") + 1] for n in SERVERS]
    assert ids == list(SERVERS) and all("--prefix" not in services[n]["command"] for n in SERVERS)
    volumes = [services[n]["volumes"][0].split(":")[0] for n in SERVERS]
    assert len(set(volumes)) == len(SERVERS) and set(volumes) <= set(COMPOSE["volumes"])
    assert all(services[n]["depends_on"] == ["zenohd"] for n in SERVERS)
    assert services["fleet-demo"]["depends_on"] == list(SERVERS)
    assert re.search(r"^EXPOSE 7447/tcp$", DOCKERFILE, re.M)


PARSERS = {"serve": "ffcomp.service.cli:build_parser", "demo": "ffcomp.sim.demo:_parser"}


def _parse(argv: list[str]) -> None:
    """argv through its subcommand's own parser (argparse exits on an unknown flag or value)."""
    import importlib

    module, name = PARSERS[argv[0]].split(":")
    getattr(importlib.import_module(module), name)().parse_args(argv[1:])


def test_every_command_exists_and_parses() -> None:
    """Each service's command and the image's default CMD are `ffcomp` subcommands whose flags the
    subcommand's parser accepts; a made-up flag is refused (the check can fail)."""
    assert re.search(r'^ENTRYPOINT \["ffcomp"\]$', DOCKERFILE, re.M)
    assert PYPROJECT["project"]["scripts"]["ffcomp"] == "ffcomp.cli:main"
    commands = [_dockerfile_cmd()] + [s["command"] for n, s in COMPOSE["services"].items() if n != "zenohd"]
    for argv in commands:
        assert argv[0] in COMMANDS and argv[0] in PARSERS, argv
        _parse(argv)
    for argv in commands:
        with pytest.raises(SystemExit):
            _parse([*argv, "--no-such-flag"])


def test_the_image_installs_what_the_package_declares() -> None:
    """Every folder the package maps is copied into the image, which installs it with pip as
    dev.py does (pyproject.toml, same package); the warm-up line runs here."""
    copied = set(re.findall(r"^COPY (\S+) \1$", DOCKERFILE, re.M))
    folders = set(PYPROJECT["tool"]["setuptools"]["package-dir"].values())
    assert folders <= copied, folders - copied
    assert re.search(r"^COPY pyproject.toml README.md ./$", DOCKERFILE, re.M)
    assert re.search(r"pip install --no-cache-dir \.", DOCKERFILE)
    warm = re.search(r'python -c "(.*)"', DOCKERFILE).group(1)
    assert subprocess.run([sys.executable, "-c", warm], capture_output=True, timeout=300).returncode == 0


def test_the_compose_topology_runs_with_the_python_router(tmp_path: Path) -> None:
    """zenohd → `ffcomp router`; the services' own commands with the router's address swapped in."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    services = COMPOSE["services"]

    def local(argv: list[str], service: str) -> list[str]:
        """The router's address swapped in, each service's volume a folder of its own."""
        out = [endpoint if a == "tcp/zenohd:7447" else a for a in argv]
        mount = services[service].get("volumes", [":"])[0].split(":")[1]
        return [str(tmp_path / service) + a[len(mount):] if mount and a.startswith(mount) else a for a in out]

    log = open(tmp_path / "procs.log", "wb")
    router = subprocess.Popen([sys.executable, "-m", "ffcomp", "router", "--listen", endpoint],
                              stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    servers: list[subprocess.Popen] = []
    try:
        wait_listening(port, router)
        for name in SERVERS:
            servers.append(subprocess.Popen([sys.executable, "-m", "ffcomp", *local(services[name]["command"], name)],
                                            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL))
        with CompensationClient(_client_of(endpoint), timeout=1.0) as client:  # both up before the demo
            deadline = time.monotonic() + 120.0
            while len(_tokens(client, "ffcomp/server/*")) < len(SERVERS):
                assert time.monotonic() < deadline, (tmp_path / "procs.log").read_text()[-2000:]
                time.sleep(0.1)
            demo_argv = local(services["fleet-demo"]["command"], "fleet-demo")
            demo = subprocess.run([sys.executable, "-m", "ffcomp", *demo_argv, "--quick"],
                                  capture_output=True, text=True, timeout=400, cwd=str(tmp_path))
            assert demo.returncode == 0, (demo.stdout[-2000:] + demo.stderr[-2000:]
                                          + (tmp_path / "procs.log").read_text()[-2000:])
            owners = {k.split("/")[2]: k.split("/")[3] for k in _tokens(client, "ffcomp/owner/**")}
            listings = client.fleet()
        result = json.loads((tmp_path / "fleet-demo" / "demo" / "demo.json").read_text())
        assert sorted(result["robots"]) == ["ssl-1", "ssl-2"]
        for r in result["robots"].values():
            assert r["rows"][-1]["vel_rmse_xy"] < 0.6 * r["rows"][0]["vel_rmse_xy"]  # learned through the router
        # each of the demo's robots (ids demo-<time>-ssl-k) has one owner: the one the hash names
        assert len(owners) == 2 and all(r.startswith("demo-") for r in owners)
        assert owners == {r: owner_of(r, SERVERS) for r in owners}
        assert sorted(listing["server"] for listing in listings) == sorted(SERVERS)  # both answer
        listed = {r["robot"]: listing["server"] for listing in listings for r in listing["robots"]}
        assert {r: s for r, s in listed.items() if r in owners} == owners  # each lists what it owns
        for name in set(owners.values()):
            assert list((tmp_path / name).rglob("*.mcap"))  # each server recorded to its own data folder
    finally:
        for server in servers:
            assert stop_process(server) == 0, (tmp_path / "procs.log").read_text()[-2000:]
        stop_process(router)
        log.close()


def _client_of(endpoint: str):
    import zenoh

    conf = zenoh.Config()
    for key, value in (("mode", '"client"'), ("connect/endpoints", json.dumps([endpoint])),
                       ("scouting/multicast/enabled", "false")):
        conf.insert_json5(key, value)
    return conf


def _tokens(client, key: str) -> list[str]:
    return [str(r.ok.key_expr) for r in client.session.liveliness().get(key, timeout=2.0) if r.ok is not None]
