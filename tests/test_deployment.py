"""docker-compose.yml and the Dockerfile agree with each other and with the CLI, and the same
topology runs here: `ffcomp router` in place of zenohd, a real server and the fleet demo as Zenoh
clients of it. (No image can be pulled or built on these machines; this is what can be checked.)"""
from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

from conftest import REPO, free_port, stop_process, wait_listening
from ffcomp.service.process import ServerProcess
from ffcomp.cli import COMMANDS

COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
DOCKERFILE = (REPO / "Dockerfile").read_text()
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


def _dockerfile_cmd() -> list[str]:
    return json.loads(re.search(r"^CMD (\[.*\])$", DOCKERFILE, re.M).group(1))


def test_compose_services_ports_and_images() -> None:
    services = COMPOSE["services"]
    assert set(services) == {"zenohd", "ffcomp", "fleet-demo"}
    router = services["zenohd"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert set(router["ports"]) == {"7447:7447/tcp", "127.0.0.1:8000:8000/tcp"}  # REST: loopback only
    cmd = router["command"]
    assert "--no-multicast-scouting" in cmd and cmd[cmd.index("--rest-http-port") + 1] == "8000"
    assert cmd[cmd.index("--listen") + 1].endswith(":7447")
    for name in ("ffcomp", "fleet-demo"):
        s = services[name]
        assert s["build"] == "."
        c = s["command"]
        assert c[c.index("--mode") + 1] == "client" and c[c.index("--connect") + 1] == "tcp/zenohd:7447"
    assert services["ffcomp"]["depends_on"] == ["zenohd"] and services["fleet-demo"]["depends_on"] == ["ffcomp"]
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

    def local(argv: list[str]) -> list[str]:
        out = [endpoint if a == "tcp/zenohd:7447" else a for a in argv]
        return [str(tmp_path / "data") if a == "/data" else str(tmp_path / "demo") if a == "/data/demo" else a
                for a in out]

    log = open(tmp_path / "procs.log", "wb")
    router = subprocess.Popen([sys.executable, "-m", "ffcomp", "router", "--listen", endpoint],
                              stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    server = None
    try:
        wait_listening(port, router)
        server = ServerProcess(local(services["ffcomp"]["command"]), command=[sys.executable, "-m", "ffcomp"],
                               listen=False, log_path=tmp_path / "server.log").start()
        demo = subprocess.run([sys.executable, "-m", "ffcomp", *local(services["fleet-demo"]["command"]),
                               "--quick"], capture_output=True, text=True, timeout=400, cwd=str(tmp_path))
        assert demo.returncode == 0, demo.stdout[-2000:] + demo.stderr[-2000:] + (tmp_path / "procs.log").read_text()[-2000:]
        result = json.loads((tmp_path / "demo" / "demo.json").read_text())
        assert sorted(result["robots"]) == ["ssl-1", "ssl-2"]
        for r in result["robots"].values():
            assert r["rows"][-1]["vel_rmse_xy"] < 0.6 * r["rows"][0]["vel_rmse_xy"]  # learned through the router
        assert list((tmp_path / "data").rglob("*.mcap"))  # the server recorded to its data folder
    finally:
        if server is not None:
            assert server.stop() == 0, server.log_tail()
        stop_process(router)
        log.close()
