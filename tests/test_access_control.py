"""Who may do what: user/password authentication, TLS with certificates made here, and the ACL of
docs/security/server.json5 (controllers predict and observe; only the admin resets or freezes).

Every server is a real `ffcomp serve` started with the shipped configuration file."""
from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from conftest import REPO, free_port
from ffcomp.clients import CompensationClient, ServerUnavailable
from ffcomp.service.process import ServerProcess

SERVER_CONFIG = REPO / "docs" / "security" / "server.json5"
USERS = {"robot": "r0b0t-pw", "admin": "adm1n-pw"}


def _client_config(endpoint: str, user: str | None, password: str | None, ca: Path | None = None) -> zenoh.Config:
    c = zenoh.Config()
    for key, value in (("mode", '"peer"'), ("connect/endpoints", json.dumps([endpoint])),
                       ("listen/endpoints", "[]"), ("scouting/multicast/enabled", "false"),
                       ("scouting/gossip/enabled", "false")):
        c.insert_json5(key, value)
    if user is not None:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if ca is not None:
        c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
    return c


class _Server:
    def __init__(self, tmp: Path, listen: str, *cfg: str) -> None:
        users = tmp / "users.txt"
        users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
        args = ["--config", str(SERVER_CONFIG), "--listen", listen,
                "--cfg", f"transport/auth/usrpwd/dictionary_file:{json.dumps(str(users))}",
                "--data", str(tmp / "data"), "--server-id", "secured", "--log-level", "WARNING"]
        for item in cfg:
            args += ["--cfg", item]
        self.process = ServerProcess(args, listen=False, log_path=tmp / "server.log").start()

    def __enter__(self) -> "_Server":
        return self

    def __exit__(self, *exc: object) -> None:
        self.process.stop(15.0)


def _connect(conf: zenoh.Config, up_within: float = 20.0) -> CompensationClient:
    client = CompensationClient(conf, timeout=1.0, admin_timeout=1.5)
    client.wait_for_server(up_within)
    return client


def _train(bot, n: int = 150) -> None:
    pending = []
    for k in range(n):
        t = k * 0.01
        r = bot.predict([0.5, 0.2, 0.3 + 0.1 * (k % 7)], t=t)
        assert not r.fallback, r.reason
        pending.append((t, [x + 0.05 for x in r.v_cmd.tolist()]))
        if k >= 10:
            t_cmd, v_meas = pending[k - 10]
            bot.observe(v_meas, t=t_cmd + 0.1)


def _wait_samples(admin_bot, at_least: int, timeout: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        info = admin_bot.info()
        if info["samples"] >= at_least or time.monotonic() > deadline:
            return info
        time.sleep(0.05)


def test_only_the_admin_may_reset_or_freeze_and_a_refused_reset_changes_nothing(tmp_path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with _Server(tmp_path, endpoint) as srv, \
            _connect(_client_config(endpoint, "robot", USERS["robot"])) as robot, \
            _connect(_client_config(endpoint, "admin", USERS["admin"])) as admin:
        assert robot.server_available() and admin.server_available(), srv.process.log_tail(2000)
        bot = robot.robot("acl-bot")
        _train(bot)
        before = _wait_samples(admin.robot("acl-bot"), 140)  # every observation sent: nothing in flight
        assert before["samples"] == 140
        # the controller's admin queries are dropped by the server's ACL: no route, no change
        for op in ("reset", "freeze", "unfreeze", "snapshot", "config"):
            with pytest.raises(ServerUnavailable):
                robot.admin("acl-bot", op)
        after = admin.robot("acl-bot").info()
        assert after["samples"] == before["samples"] and after["updates"] == before["updates"]
        assert after["frozen"] is False
        # controllers keep predicting and can read the fleet listing
        assert not bot.predict([0.1, 0.1, 0.1]).fallback
        assert any(e["robot"] == "acl-bot" for listing in robot.fleet() for e in listing["robots"])
        # the admin may
        assert admin.admin("acl-bot", "reset")["ok"] is True
        deadline = time.monotonic() + 5.0
        while admin.robot("acl-bot").info()["updates"] != 0:  # the model is new (samples counts on)
            assert time.monotonic() < deadline, "the admin's reset did not take effect"
            time.sleep(0.05)


@pytest.mark.parametrize("user, password", [("robot", "wrong"), (None, None), ("mallory", "x")])
def test_wrong_or_missing_credentials_get_no_link(tmp_path, user, password) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with _Server(tmp_path, endpoint), _connect(_client_config(endpoint, "admin", USERS["admin"])) as admin:
        assert admin.server_available()  # the server is up for those who may use it
        with CompensationClient(_client_config(endpoint, user, password), timeout=0.5, admin_timeout=0.5) as c:
            assert not c.wait_for_server(2.0)
            r = c.robot("intruder").predict([0.1, 0.2, 0.3])
            assert r.fallback and r.reason == "no_server"
        assert all(e["robot"] != "intruder" for listing in admin.fleet() for e in listing["robots"])


def _certificates(d: Path) -> tuple[Path, Path, Path]:
    """A CA and a server certificate for 'localhost', made with openssl."""
    ca_key, ca, key, csr, cert = (d / n for n in ("ca.key", "ca.pem", "server.key", "server.csr", "server.pem"))
    ext = d / "ext.cnf"
    ext.write_text("subjectAltName=DNS:localhost\n")
    for cmd in (
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", ca_key, "-out", ca,
         "-days", "2", "-subj", "/CN=ffcomp test CA"],
        ["openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", csr, "-subj", "/CN=localhost"],
        ["openssl", "x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial", "-out", cert,
         "-days", "2", "-extfile", ext],
    ):
        subprocess.run([str(c) for c in cmd], check=True, capture_output=True, timeout=60)
    return ca, key, cert


def test_tls_with_certificates_made_here(tmp_path) -> None:
    ca, key, cert = _certificates(tmp_path)
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    tls = (f"transport/link/tls/listen_private_key:{json.dumps(str(key))}",
           f"transport/link/tls/listen_certificate:{json.dumps(str(cert))}")
    with _Server(tmp_path, endpoint, *tls) as srv:
        with _connect(_client_config(endpoint, "robot", USERS["robot"], ca=ca)) as robot:
            assert robot.server_available(), srv.process.log_tail(2000)
            assert not robot.robot("tls-bot").predict([0.1, 0.2, 0.3]).fallback
        # without the CA the server's certificate is not trusted: no link
        with CompensationClient(_client_config(endpoint, "robot", USERS["robot"]), timeout=0.5) as c:
            assert not c.wait_for_server(2.0)
