"""Deployment security on loopback, with real processes (docs/deploy.md):

* access control: the compose stack's own router config (docker/config/router.json5) run by a
  Zenoh router process, the service behind it, and clients with the stack's credentials: each
  forbidden get/put is refused (and the service's counters prove it never arrived), each allowed
  one works, only the service publishes safe commands, reset needs the operator's permission,
  a client without valid credentials cannot connect;
* TLS and mutual TLS: certificates made in the test with the openssl commands docs/deploy.md
  gives; a client without a valid certificate cannot reach the service;
* configuration loading: only the operator-configured ``module:function`` is imported; no request
  payload or key is ever evaluated or imported.
"""

from __future__ import annotations

import ast
import json
import os
import pathlib
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from rta_service.service.client import RTAClient, RTAUnavailable
from rta_service.service.config import ZenohSettings, zenoh_config
from service_procs import ep, free_port

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIG = ROOT / "docker" / "config"
READY_TIMEOUT = 90.0
X = np.array([0.0, 0.0, -1.0, 1.0, -2.0, 2.0, 5.0])  # the demo scenario: 3 agents (px, py), p_max


class Started:
    """A subprocess whose stdout lines are collected; stopped with SIGTERM (SIGKILL if it hangs)."""

    def __init__(self, argv: list[str], log_dir: pathlib.Path, env: dict | None = None):
        self.argv = argv
        self.lines: list[str] = []
        self.err_path = log_dir / f"{pathlib.Path(argv[1]).stem}-{id(self)}.err"
        self._err = open(self.err_path, "w")
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self._err, text=True,
                                  env=dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu", **(env or {})))
        self._t = threading.Thread(target=lambda: [self.lines.append(line.rstrip("\n")) for line in self.p.stdout],
                                   daemon=True)
        self._t.start()

    def wait_line(self, prefix: str, timeout: float = READY_TIMEOUT) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for line in list(self.lines):
                if line.startswith(prefix):
                    return line
            if self.p.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{self.argv}: no {prefix!r} line (rc={self.p.poll()}): {self.stderr()}")

    def stderr(self) -> str:
        self._err.flush()
        return self.err_path.read_text()[-3000:]

    def stop(self) -> int:
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(20)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
        self._t.join(5)
        self._err.close()
        return self.p.returncode


def rta(*args: str) -> list[str]:
    return [sys.executable, "-m", "rta_service.cli", *args]


def session(connect: str, config_file: str | os.PathLike | None, mode: str = "client", **extra) -> zenoh.Session:
    """A client session as a deployment's client opens it: the settings over its json5 file."""
    settings = ZenohSettings(mode=mode, listen=[], connect=[connect], connect_timeout_ms=3000,
                             config_file=None if config_file is None else str(config_file), extra=extra)
    return zenoh.open(zenoh_config(settings))


def client_of(sess: zenoh.Session, timeout: float = 2.0, ready: float = 10.0) -> RTAClient:
    """An RTAClient on ``sess`` once the service's token is seen; the session is closed when it is not (an open
    session left behind keeps the test process from exiting)."""
    try:
        c = RTAClient(session=sess, timeout=timeout)
        c.wait_ready(ready)
    except BaseException:
        sess.close()
        raise
    return c


def counters(c: RTAClient, agent: str) -> dict:
    return c.status()["counters"][agent]


# ====================================================================== access control
PROBE_CONFIGURED = """
import pathlib, os
pathlib.Path(os.environ["RTA_PROBE_DIR"], "configured").write_text("imported")
from rta_service.service.demo import make_scenario as make
"""
PROBE_EVIL = """
import pathlib, os
pathlib.Path(os.environ["RTA_PROBE_DIR"], "evil").write_text("imported")
def make(**kw):
    pathlib.Path(os.environ["RTA_PROBE_DIR"], "evil-called").write_text("called")
"""


@pytest.fixture(scope="module")
def acl_stack(tmp_path_factory):
    """The compose stack's router config (uav1's keys renamed agent1's: the demo scenario's agent) and
    credentials, a router process enforcing it, and one service (replica a1) behind it."""
    tmp = tmp_path_factory.mktemp("acl")
    text = (CONFIG / "router.json5").read_text()
    assert text.count("rta/rta/uav1/") >= 6  # the agent's own keys (not the bridge's username)
    (tmp / "router.json5").write_text(text.replace("rta/rta/uav1/", "rta/rta/agent1/"))
    port = free_port()
    router = Started([sys.executable, str(ROOT / "tests" / "zenoh_router.py"), str(tmp / "router.json5"),
                      f'listen/endpoints=["{ep(port)}"]',
                      f'transport/auth/usrpwd/dictionary_file={json.dumps(str(CONFIG / "users.txt"))}'], tmp)
    service = None
    try:
        router.wait_line("READY")
        service = Started(rta("serve", "--scenario", "rta_service.service.demo:make_scenario", "--filter-kind", "demo",
                              "--zenoh-mode", "client", "--connect", ep(port), "--no-listen",
                              "--zenoh-config", str(CONFIG / "zenoh-service-1.json5")), tmp)
        service.wait_line("READY")
        yield {"router": ep(port)}
    finally:
        if service is not None:
            assert service.stop() == 0, service.stderr()
        router.stop()


@pytest.fixture(scope="module")
def bridge(acl_stack):
    c = client_of(session(acl_stack["router"], CONFIG / "zenoh-bridge.json5"))
    yield c
    c.session.close()


@pytest.fixture(scope="module")
def operator(acl_stack):
    c = client_of(session(acl_stack["router"], CONFIG / "zenoh-operator.json5"))
    yield c
    c.session.close()


def test_named_client_decides_its_own_agent_only(bridge, operator):
    before = counters(operator, "agent2")["requests"]
    reply = bridge.filter("agent1", X, [0.5, 0.0], 0.1, t=time.time())
    assert reply.status == "ok" and np.allclose(reply.u, [0.5, 0.0])
    with pytest.raises(RTAUnavailable):  # the router drops the query: no queryable ever sees it
        bridge.filter("agent2", X, [0.5, 0.0], 0.1, t=time.time())
    assert counters(operator, "agent2")["requests"] == before


def test_an_rtaclient_authenticates_with_its_own_zenoh_config_file(acl_stack):
    """RTAClient(zenoh_config_file=...): the deployment's client file (user/password) as the session's base;
    the same client without it is not let in by the router."""
    c = RTAClient(connect=[acl_stack["router"]], mode="client", timeout=2.0, connect_timeout_ms=3000,
                  zenoh_config_file=str(CONFIG / "zenoh-bridge.json5"))
    try:
        c.wait_ready(10.0)
        # a fresh client's seq counter starts at 0; the module's other clients already used agent1's seqs
        reply = c.filter("agent1", X, [0.5, 0.0], 0.1, t=time.time(), seq=time.time_ns() // 1000)
        assert reply.status == "ok" and np.allclose(reply.u, [0.5, 0.0])
    finally:
        c.close()
    with pytest.raises(Exception):  # no credentials: the router refuses the session (or it never sees the service)
        anon = RTAClient(connect=[acl_stack["router"]], mode="client", timeout=1.0, connect_timeout_ms=2000)
        try:
            anon.wait_ready(2.0)
        finally:
            anon.close()


def test_a_missing_client_or_router_zenoh_config_file_is_a_clear_error(tmp_path):
    from rta_service.service.config import ConfigError

    with pytest.raises(ConfigError, match="no such Zenoh config file"):
        RTAClient(connect=[ep(free_port())], mode="client", zenoh_config_file=str(tmp_path / "missing.json5"))
    r = subprocess.run(rta("router", "--listen", ep(free_port()), "--zenoh-config", str(tmp_path / "missing.json5")),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "missing.json5" in r.stderr, (r.returncode, r.stderr)


def test_the_router_takes_a_zenoh_config_file_as_its_base(tmp_path):
    """rta-service router --zenoh-config: the file's keys apply (here: the admin space, which a status
    query through the router then reaches), the flags' endpoints over it."""
    (tmp_path / "router.json5").write_text('{ adminspace: { enabled: true, permissions: { read: true } } }')
    port = free_port()
    router = subprocess.Popen(rta("router", "--listen", ep(port), "--zenoh-config", str(tmp_path / "router.json5")),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = router.stdout.readline()
        assert line.startswith("READY"), (line, router.stderr.read() if router.poll() is not None else "")
        s = session(ep(port), None)
        try:
            replies = list(s.get("@/*/router/**", timeout=5.0))
            assert any(r.ok is not None for r in replies), "the admin space the file enabled did not answer"
        finally:
            s.close()
    finally:
        router.terminate()
        router.wait(15)


def test_operator_may_not_ask_for_decisions(operator):
    before = counters(operator, "agent1")["requests"]
    with pytest.raises(RTAUnavailable):
        operator.filter("agent1", X, [0.5, 0.0], 0.1, t=time.time())
    assert counters(operator, "agent1")["requests"] == before


def until(predicate, act, timeout: float = 5.0, period: float = 0.1) -> bool:
    """Repeat ``act()`` every ``period`` until ``predicate()`` (a first put right after a publisher is declared
    may be dropped while the declarations propagate), at most ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        act()
        time.sleep(period)
        if predicate():
            return True
    return predicate()


def test_desired_commands_only_for_its_own_agent(bridge, operator):
    heard: dict[str, list] = {"agent1": [], "agent2": []}
    subs = [bridge.session.declare_subscriber(f"rta/rta/{a}/safe", lambda s, a=a: heard[a].append(s))
            for a in heard]
    published = {a: counters(operator, a)["safe_published"] for a in heard}

    def stream_both():
        for a in heard:  # the same traffic for both; the router lets only agent1's through
            bridge.publish_state(a, time.time(), X)
            bridge.publish_desired(a, [0.2, 0.0], 0.1, t=time.time())

    try:
        assert until(lambda: heard["agent1"], stream_both), \
            f"no safe command for the bridge's own agent: {counters(operator, 'agent1')}"
        assert counters(operator, "agent1")["safe_published"] > published["agent1"]
        assert counters(operator, "agent2")["safe_published"] == published["agent2"]
        assert heard["agent2"] == []  # nor may it listen to another agent's safe commands
    finally:
        for s in subs:
            s.undeclare()
        operator.reset()  # disarm the watchdog the desired stream armed


def test_only_the_service_publishes_safe_commands(acl_stack, bridge, operator):
    """A forged safe command from a named client never reaches a subscriber of that key; the same bytes
    put under the service's identity do (so the refusal is the router's, not a lost put)."""
    forged = b'{"v": 1, "seq": 1, "u": [9.0, 9.0], "intervening": false, "status": "ok"}'
    listener = session(acl_stack["router"], CONFIG / "zenoh-bridge.json5")
    as_service = session(acl_stack["router"], None,
                         **{"transport/auth/usrpwd": {"user": "rta-service", "password": "change-me-service"}})
    heard: list[bytes] = []
    sub = listener.declare_subscriber("rta/rta/agent1/safe", lambda s: heard.append(s.payload.to_bytes()))
    try:
        assert until(lambda: forged in heard, lambda: as_service.put("rta/rta/agent1/safe", forged))
        heard.clear()

        def forge():
            bridge.session.put("rta/rta/agent1/safe", forged)
            operator.session.put("rta/rta/agent1/safe", forged)

        assert not until(lambda: forged in heard, forge, timeout=1.5, period=0.05)
        # while the service's own safe commands reach the same listener
        assert until(lambda: heard, lambda: (bridge.publish_state("agent1", time.time(), X),
                                            bridge.publish_desired("agent1", [0.1, 0.0], 0.1, t=time.time())))
        assert forged not in heard and json.loads(heard[0])["status"] in ("ok", "fail_safe")
    finally:
        sub.undeclare()
        listener.close()
        as_service.close()
        operator.reset()


def test_reset_needs_its_own_permission(bridge, operator):
    bridge.filter("agent1", X, [0.1, 0.0], 0.1, seq=1000, t=time.time())
    for agent in (None, "agent1"):
        with pytest.raises(RTAUnavailable):
            bridge.reset(agent)
    # the refused resets reset nothing: seq 1000 is still the last accepted one
    with pytest.raises(Exception, match="seq_regression"):
        bridge.filter("agent1", X, [0.1, 0.0], 0.1, seq=10, t=time.time())
    assert operator.reset("agent1") == ["agent1"]
    assert bridge.filter("agent1", X, [0.1, 0.0], 0.1, seq=10, t=time.time()).status == "ok"
    assert sorted(operator.reset()) == ["agent1", "agent2", "agent3"]


@pytest.mark.parametrize("credentials", [None, {"user": "bridge-uav1", "password": "wrong"},
                                         {"user": "intruder", "password": "change-me-bridge"}])
def test_a_client_without_valid_credentials_cannot_connect(acl_stack, credentials):
    extra = {} if credentials is None else {"transport/auth/usrpwd": credentials}
    with pytest.raises(zenoh.ZError):
        session(acl_stack["router"], None, **extra)


def test_health_check_names_its_replica(acl_stack):
    base = ["health", "--zenoh-mode", "client", "--connect", acl_stack["router"], "--timeout", "3"]
    ok = subprocess.run(rta(*base, "--zenoh-config", str(CONFIG / "zenoh-health.json5"), "--zid", "a1"),
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["instance"]["zid"] == "a1"
    other = subprocess.run(rta(*base, "--zenoh-config", str(CONFIG / "zenoh-health.json5"), "--zid", "a2"),
                           capture_output=True, text=True, timeout=60)
    assert other.returncode == 1 and "no status reply from instance 'a2'" in other.stderr
    anonymous = subprocess.run(rta(*base), capture_output=True, text=True, timeout=60)
    assert anonymous.returncode == 1 and "unhealthy" in anonymous.stderr


# ====================================================================== configuration loading
LOADERS = {"scenario.py", "filter_source.py"}  # they import the operator's --scenario / --filter module:function


def test_the_service_package_never_evaluates_or_imports_by_name_outside_the_loaders():
    """No eval/exec/compile/pickle in the service, and ``importlib`` only where the operator's
    configured name is resolved (the ``[scenario]`` and ``--filter`` factories)."""
    banned_calls = {"eval", "exec", "compile", "__import__"}
    banned_modules = {"pickle", "marshal", "shelve", "dill"}
    found = []
    for path in sorted((ROOT / "rta_service" / "service").glob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in banned_calls:
                found.append(f"{path.name}:{node.lineno} {node.func.id}()")
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                for n in names:
                    if n.split(".")[0] in banned_modules:
                        found.append(f"{path.name}:{node.lineno} import {n}")
                    if n.split(".")[0] == "importlib" and n != "importlib.metadata" and path.name not in LOADERS:
                        found.append(f"{path.name}:{node.lineno} import {n}")
    assert found == []


# ====================================================================== TLS and mutual TLS
OPENSSL = shutil.which("openssl")


def make_certs(d: pathlib.Path) -> dict[str, pathlib.Path]:
    """A CA, a server certificate for localhost, a client certificate from the CA, and a client
    certificate from another CA: the openssl commands of docs/deploy.md ("TLS")."""
    def run(*args: str) -> None:
        subprocess.run([OPENSSL, *args], cwd=d, check=True, capture_output=True, timeout=60)

    for ca in ("ca", "rogue-ca"):
        run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "30", "-subj", f"/CN={ca}",
            "-keyout", f"{ca}.key", "-out", f"{ca}.pem")
    # an extension file makes each an X.509 v3 certificate (rustls refuses v1: UnsupportedCertVersion)
    (d / "server.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth\n")
    (d / "client.ext").write_text("extendedKeyUsage=clientAuth\n")
    for name, ca, ext in (("server", "ca", "server.ext"), ("client", "ca", "client.ext"),
                          ("rogue-client", "rogue-ca", "client.ext")):
        run("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={name}", "-keyout", f"{name}.key", "-out", f"{name}.csr")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
            "-days", "30", "-out", f"{name}.pem", "-extfile", ext)
    return {p.stem: p for p in d.iterdir() if p.suffix == ".pem"}  # each key beside its certificate (.key)


@pytest.fixture(scope="module")
def mtls_service(tmp_path_factory):
    if OPENSSL is None:
        pytest.fail("the TLS tests need the openssl command line (apt-get install openssl)")
    tmp = tmp_path_factory.mktemp("tls")
    certs = make_certs(tmp)
    (tmp / "zenoh-tls.json5").write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(certs["ca"]), "listen_private_key": str(certs["server"].with_suffix(".key")),
        "listen_certificate": str(certs["server"]), "enable_mtls": True}}}}))
    (tmp / "probe_configured.py").write_text(PROBE_CONFIGURED)
    (tmp / "probe_evil.py").write_text(PROBE_EVIL)
    port = free_port()
    proc = Started(rta("serve", "--scenario", "probe_configured:make", "--filter-kind", "demo",
                       "--listen", f"tls/localhost:{port}", "--zenoh-config", str(tmp / "zenoh-tls.json5")), tmp,
                   env={"PYTHONPATH": f"{tmp}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "RTA_PROBE_DIR": str(tmp)})
    try:
        proc.wait_line("READY")
        yield {"port": port, "certs": certs, "tmp": tmp, "proc": proc}
    finally:
        assert proc.stop() == 0, proc.stderr()


def tls_client(port: int, root: pathlib.Path, cert: pathlib.Path | None, ready: float = 10.0) -> RTAClient:
    tls = {"root_ca_certificate": str(root)}
    if cert is not None:
        # enable_mtls on the client too: without it zenoh sends no certificate (the server: CertificateRequired)
        tls.update(connect_private_key=str(cert.with_suffix(".key")), connect_certificate=str(cert), enable_mtls=True)
    s = session(f"tls/localhost:{port}", None, mode="peer", **{"transport/link/tls": tls, "listen/endpoints": []})
    return client_of(s, timeout=2.0, ready=ready)


def test_mtls_client_with_a_certificate_from_the_ca_is_served(mtls_service):
    certs = mtls_service["certs"]
    c = tls_client(mtls_service["port"], certs["ca"], certs["client"])
    try:
        assert c.filter("agent1", X, [0.5, 0.0], 0.1, t=0.0).status == "ok"
    finally:
        c.reset()
        c.session.close()


@pytest.mark.parametrize("case", ["no client certificate", "client certificate of another CA",
                                  "server not trusted (another root)", "plain tcp"])
def test_mtls_refuses_a_client_without_a_valid_certificate(mtls_service, case):
    certs, port = mtls_service["certs"], mtls_service["port"]
    with pytest.raises((RTAUnavailable, zenoh.ZError)):
        if case == "plain tcp":
            client_of(session(f"tcp/127.0.0.1:{port}", None, mode="peer", **{"listen/endpoints": []}), ready=3.0)
        else:
            root, cert = {"no client certificate": (certs["ca"], None),
                          "client certificate of another CA": (certs["ca"], certs["rogue-client"]),
                          "server not trusted (another root)": (certs["rogue-ca"], certs["client"])}[case]
            tls_client(port, root, cert, ready=3.0).session.close()


def test_no_request_is_ever_evaluated_or_imported(mtls_service):
    """The mTLS service serves ``probe_configured:make`` (imported: the operator named it); requests
    naming ``probe_evil:make`` in every field and key, from a client it lets in, never import it."""
    tmp, certs = mtls_service["tmp"], mtls_service["certs"]
    assert (tmp / "configured").read_text() == "imported"
    c = tls_client(mtls_service["port"], certs["ca"], certs["client"])
    evil = "probe_evil:make"
    try:
        bodies = [json.dumps(b).encode() for b in (
            {"v": 1, "seq": 1, "t": 0.0, "x": [evil] * 7, "u_des": [evil, evil], "dt": evil},
            {"v": 1, "seq": 2, "t": 0.0, "x": X.tolist(), "u_des": [0.0, 0.0], "dt": 0.1, "scenario": evil,
             "factory": evil, "filter_kind": evil, "__import__": evil},
            {"v": evil, "scenario": {"factory": evil}},
        )] + [evil.encode(), b"__import__('probe_evil')"]
        for body in bodies:
            for agent in ("agent1", evil, "probe_evil"):
                try:
                    c.filter_raw(agent, body, timeout=1.0)
                except Exception:  # noqa: BLE001 - refused is fine; what matters is what it never did
                    pass
                c.session.put(f"rta/rta/{agent}/desired", body)
                c.session.put(f"rta/rta/{agent}/state", body)
            for key in ("rta/rta/reset", "rta/rta/agent1/reset", "rta/rta/status"):
                list(c.session.get(key, payload=body, timeout=1.0))
        time.sleep(0.5)
        status = c.status()
        assert status["agents"] == ["agent1", "agent2", "agent3"]
        assert not (tmp / "evil").exists() and not (tmp / "evil-called").exists()
        assert "probe_evil" not in mtls_service["proc"].stderr()
    finally:
        c.reset()
        c.session.close()


@pytest.mark.parametrize("content,expect", [(None, "no such Zenoh config file"),
                                            ("{ transport: { link: { tls: { bogus: 1 } } } }", "not a valid Zenoh config"),
                                            ("{ not json5", "not a valid Zenoh config")])
def test_a_missing_or_invalid_zenoh_config_file_is_a_usage_error_naming_it(tmp_path, content, expect):
    path = tmp_path / "zenoh.json5"
    if content is not None:
        path.write_text(content)
    done = subprocess.run(rta("serve", "--scenario", "rta_service.service.demo:make_scenario", "--filter-kind", "demo",
                              "--listen", ep(free_port()), "--zenoh-config", str(path)),
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert "--zenoh-config" in done.stderr and str(path) in done.stderr and expect in done.stderr
    assert "READY" not in done.stdout


def test_config_file_key_is_checked_where_it_is_set(tmp_path):
    from rta_service.cli import build_parser
    from rta_service.service.cli import build_config
    from rta_service.service.config import ConfigError, from_dict

    with pytest.raises(ConfigError, match="zenoh.config_file"):
        from_dict({"zenoh": {"config_file": ""}})
    toml = tmp_path / "svc.toml"
    toml.write_text(f'[scenario]\nname = "integrator"\n[zenoh]\nconfig_file = "{tmp_path / "absent.json5"}"\n')
    args = build_parser().parse_args(["serve", "--config", str(toml)])
    with pytest.raises(ConfigError, match=r"'zenoh.config_file': no such Zenoh config file"):
        build_config(args)
    good = tmp_path / "z.json5"
    good.write_text('{ id: "b1", transport: { link: { tx: { batch_size: 8192 } } } }')
    toml.write_text(f'[scenario]\nname = "integrator"\n[zenoh]\nconfig_file = "{good}"\n')
    cfg = build_config(build_parser().parse_args(["serve", "--config", str(toml), "--lease-ms", "500"]))
    z = zenoh_config(cfg.zenoh)
    assert json.loads(z.get_json("id")) == "b1"  # from the file
    assert json.loads(z.get_json("transport/link/tx/batch_size")) == 8192
    assert json.loads(z.get_json("transport/link/tx/lease")) == 500  # the service's own keys set over it
    assert json.loads(z.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
