"""docker/: the Dockerfiles and compose.yaml checked against the real CLI and the package's files, and
the image's install steps run in a fresh virtual environment (no Docker daemon here; docker/smoke.sh
builds and runs the stack where one exists).

* every command, entry point and health check they run parses with the real argparse parser
  (``rta_service.cli.build_parser()``; ``rta-mavlink-bridge`` is ``rta-service bridge mavlink``), and
  each program is a console script of pyproject.toml;
* every path they name exists: build-context COPY sources in the repository, config files through the
  compose volume that mounts them; the mounted service config loads and its scenario builds; the
  json5 files are valid Zenoh configs;
* every port: a published or exposed port is one its process listens on; every endpoint a container
  connects to is a compose service listening on that port; each replica's health check names that
  replica's own Zenoh id;
* the final stages: a non-root user, no compiler installed, the compiled FMUs copied in;
* the install steps (docker/install.sh, as the Dockerfile's RUN calls it): ``pip wheel``, a fresh
  venv with that wheel, the FMUs compiled into the cache; then that venv's ``rta-service serve``
  answers a status query and its ``rta-service health`` says healthy. Its dependencies are the ones
  already installed (``--no-deps --no-index`` and a ``.pth``): the wheel and the package data are
  what is tested, not PyPI. Measured here (2 shared cores, loaded): about 30 s wall; set
  ``RTA_SKIP_WHEEL=1`` to skip it where no package index is reachable (pip wheel fetches setuptools).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import pathlib
import re
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
from importlib.metadata import version

import pytest
import yaml
import zenoh

from rta_service.cli import build_parser
from rta_service.service import config as C
from rta_service.service.scenario import load_scenario
from service_procs import ep, free_port

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
COMPOSE = yaml.safe_load((DOCKER / "compose.yaml").read_text())
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
PROGRAMS = {"rta-service": [], "rta-mavlink-bridge": ["bridge", "mavlink"]}  # console script -> rta-service argv
COMPILERS = ("gcc", "g++", "clang", "build-essential", "cc ")


# ---------------------------------------------------------------------------------------- parsing
def dockerfile(path: pathlib.Path) -> list[list[tuple[str, str]]]:
    """The stages of a Dockerfile, each a list of (INSTRUCTION, arguments) with continuations joined."""
    stages: list[list[tuple[str, str]]] = []
    text = re.sub(r"\\\n", " ", path.read_text())
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        instr, _, args = line.partition(" ")
        if instr.upper() == "FROM":
            stages.append([])
        stages[-1].append((instr.upper(), args.strip()))
    return stages


def exec_form(args: str) -> list[str]:
    """An exec-form (JSON array) argument; a shell-form one is refused: it would hide the argv."""
    value = json.loads(args)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value), args
    return value


def parse_cli(argv: list[str]):
    """Parse ``argv`` (program first) with the real parser; fails naming the bad option."""
    program, *rest = argv
    assert program in SCRIPTS, f"{program!r} is not a console script of pyproject.toml ({sorted(SCRIPTS)})"
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = build_parser().parse_args(PROGRAMS[program] + rest)
    except SystemExit:
        pytest.fail(f"{argv} does not parse: {err.getvalue().strip()}")
    assert getattr(args, "func", None), f"{argv} names no command"
    return args


def flag(argv: list[str], name: str) -> str:
    assert name in argv, f"{name} not in {argv}"
    return argv[argv.index(name) + 1]


def port_of(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


# ---------------------------------------------------------------------------------------- Dockerfiles
DOCKERFILES = {"Dockerfile": "rta-service", "Dockerfile.bridge": "rta-mavlink-bridge"}


@pytest.mark.parametrize("name", sorted(DOCKERFILES))
def test_dockerfile_copies_what_exists_and_runs_the_real_cli(name):
    stages = dockerfile(DOCKER / name)
    assert len(stages) == 2, "a build stage and a final stage"
    build, final = stages
    for instr, args in build:
        if instr == "COPY" and not args.startswith("--from"):
            *sources, _dest = args.split()
            for src in sources:
                assert (ROOT / src).exists(), f"{name}: COPY {src}: no such path in the build context"
    entry = exec_form(dict(final)["ENTRYPOINT"])
    assert entry[0] in SCRIPTS and len(entry) == 1
    if entry[0] == "rta-service":
        parse_cli(entry + exec_form(dict(final)["CMD"]))
    copies_from_build = [args for instr, args in final if instr == "COPY"]
    assert copies_from_build and all(a.startswith("--from=build") for a in copies_from_build)
    assert "/opt/rta/venv/bin" in dict(final)["ENV"]


@pytest.mark.parametrize("name", sorted(DOCKERFILES))
def test_final_stage_is_slim_non_root_and_without_compilers(name):
    final = dockerfile(DOCKER / name)[1]
    assert final[0][1].endswith("-slim"), final[0]
    users = [args for instr, args in final if instr == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert any(instr == "RUN" and f"useradd --system --uid {10001}" in args for instr, args in final)
    runs = " ".join(args for instr, args in final if instr == "RUN")
    assert "apt-get install" not in runs and not any(c in runs for c in COMPILERS)


def test_service_image_builds_the_fmus_in_the_build_stage_and_checks_health_with_the_real_cli():
    build, final = dockerfile(DOCKER / "Dockerfile")
    runs = [args for instr, args in build if instr == "RUN"]
    assert any("gcc" in r and "g++" in r for r in runs)  # the compilers live in the build stage only
    install = [r for r in runs if r.startswith("rta-install ")]
    assert install == ["rta-install /src /wheels /opt/rta/venv /opt/rta/cache"]
    assert ("COPY", "docker/install.sh /usr/local/bin/rta-install") in build
    assert ("COPY", "--from=build --chown=rta:rta /opt/rta/cache /opt/rta/cache") in final
    assert "RTA_SERVICE_CACHE=/opt/rta/cache" in dict(final)["ENV"]
    health = dict(final)["HEALTHCHECK"]
    argv = exec_form(health.split(" CMD ", 1)[1])
    parse_cli(argv)
    assert argv[:2] == ["rta-service", "health"]
    # the health check's endpoint is the one the default command listens on, and EXPOSE names it
    cmd = exec_form(dict(final)["CMD"])
    assert port_of(flag(argv, "--connect")) == port_of(flag(cmd, "--listen")) == int(dict(final)["EXPOSE"])


# ---------------------------------------------------------------------------------------- compose
def argv_of(name: str) -> list[str]:
    """The argv a compose service runs: its entrypoint (or its image's) and its command."""
    svc = COMPOSE["services"][name]
    entry = svc.get("entrypoint")
    if entry is None:
        dockerfile_name = svc.get("build", {}).get("dockerfile") or next(
            COMPOSE["services"][o]["build"]["dockerfile"] for o in COMPOSE["services"]
            if COMPOSE["services"][o].get("image") == svc["image"] and "build" in COMPOSE["services"][o])
        entry = exec_form(dict(dockerfile(ROOT / dockerfile_name)[1])["ENTRYPOINT"])
    return list(entry) + list(svc["command"])


def mounted(name: str, container_path: str) -> pathlib.Path:
    """The host file behind ``container_path`` through the service's volumes (relative to docker/)."""
    for vol in COMPOSE["services"][name].get("volumes", []):
        host, target, *_ = vol.split(":")
        if container_path == target or container_path.startswith(target.rstrip("/") + "/"):
            path = (DOCKER / host / os.path.relpath(container_path, target)).resolve()
            assert path.exists(), f"{name}: {container_path} -> {path}: no such file on the host"
            return path
    pytest.fail(f"{name}: {container_path} is not mounted (volumes {COMPOSE['services'][name].get('volumes')})")


OURS = ["rta-service-1", "rta-service-2", "vehicle", "bridge"]


@pytest.mark.parametrize("name", OURS)
def test_compose_commands_parse_and_their_files_exist(name):
    argv = argv_of(name)
    parse_cli(argv)
    for arg in argv:
        if arg.startswith("/etc/"):
            mounted(name, arg)


def test_compose_router_is_the_official_image_with_the_mounted_acl_config():
    router = COMPOSE["services"]["router"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert router["image"].split(":")[1] == version("eclipse-zenoh")  # zenohd speaks the Python sessions' release
    conf = mounted("router", flag(router["command"], "-c"))
    zenoh.Config.from_file(str(conf))
    text = conf.read_text()
    dictionary = re.search(r'dictionary_file:\s*"([^"]+)"', text).group(1)
    mounted("router", dictionary)
    listen = re.search(r'listen:\s*{\s*endpoints:\s*\["([^"]+)"\]', text).group(1)
    published = [int(p.split(":")[1]) for p in router["ports"]]
    assert published == [port_of(listen)]


@pytest.mark.parametrize("replica,zid", [("rta-service-1", "a1"), ("rta-service-2", "a2")])
def test_each_replica_loads_its_config_and_its_health_check_names_it(replica, zid):
    argv = argv_of(replica)
    cfg = C.load(str(mounted(replica, flag(argv, "--config"))))
    own = mounted(replica, flag(argv, "--zenoh-config"))
    assert re.search(r'\bid:\s*"([0-9a-f]+)"', own.read_text()).group(1) == zid
    zenoh.Config.from_file(str(own))
    health = COMPOSE["services"][replica]["healthcheck"]["test"]
    assert health[0] == "CMD"
    parse_cli(health[1:])
    assert flag(health, "--zid") == zid
    zenoh.Config.from_file(str(mounted(replica, flag(health, "--zenoh-config"))))
    # both reach the router: a compose service, on the port the router listens on
    for endpoint in cfg.zenoh.connect + [flag(health, "--connect")]:
        host = endpoint.split("/", 1)[1].rsplit(":", 1)[0]
        assert host in COMPOSE["services"], endpoint
        assert port_of(endpoint) == 7447
    assert cfg.zenoh.mode == "client" == flag(health, "--zenoh-mode")
    scenario = load_scenario(cfg.scenario, cfg.scenario_options)
    assert C.check_against_scenario(cfg, scenario) == ["uav1"]


def test_bridge_and_vehicle_meet_on_the_ports_they_name():
    bridge = argv_of("bridge")
    vehicle = argv_of("vehicle")
    # the vehicle sends to the bridge's autopilot side; the offboard side is the published port
    endpoint = flag(vehicle, "--endpoint")
    assert endpoint.startswith("udpout:bridge:")
    assert port_of(flag(bridge, "--autopilot")) == port_of(endpoint)
    published = COMPOSE["services"]["bridge"]["ports"]
    assert published == [f"{port_of(flag(bridge, '--offboard'))}:{port_of(flag(bridge, '--offboard'))}/udp"]
    assert flag(bridge, "--agent") == "uav1"
    exposed = dict(dockerfile(DOCKER / "Dockerfile.bridge")[1])["EXPOSE"].split()
    assert sorted(exposed) == sorted(f"{port_of(flag(bridge, f))}/udp" for f in ("--autopilot", "--offboard"))


@pytest.mark.parametrize("docker", ["absent", "no daemon"])
def test_smoke_script_skips_clearly_without_a_daemon(tmp_path, docker):
    """Without a docker command, or with one whose daemon does not answer (a stand-in ``docker`` whose
    ``info`` fails, as here), it builds nothing, says SKIPPED and why, and exits 0."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("sh", "dirname"):
        os.symlink(shutil.which(tool), bin_dir / tool)
    if docker == "no daemon":
        fake = bin_dir / "docker"
        fake.write_text("#!/bin/sh\n[ \"$1\" = info ] && exit 1\necho \"docker $*\" >> \"$0.calls\"\nexit 1\n")
        fake.chmod(0o755)
    out = subprocess.run([str(bin_dir / "sh"), str(DOCKER / "smoke.sh")], capture_output=True, text=True,
                         timeout=60, env={"PATH": str(bin_dir)})
    assert out.returncode == 0, out.stdout + out.stderr
    reason = "no docker command" if docker == "absent" else "no Docker daemon reachable"
    assert out.stdout.startswith("SKIPPED: ") and reason in out.stdout, out.stdout
    assert not (bin_dir / "docker.calls").exists()  # nothing was built or run


# ---------------------------------------------------------------------------------------- install steps
@pytest.mark.skipif(os.environ.get("RTA_SKIP_WHEEL") == "1", reason="RTA_SKIP_WHEEL=1 (no package index)")
def test_install_steps_in_a_fresh_venv_serve_and_answer_status(tmp_path):
    build = dockerfile(DOCKER / "Dockerfile")[0]
    context = tmp_path / "context"  # the build stage's COPYs, into a copy (pip wheel writes into its source)
    for instr, args in build:
        if instr == "COPY" and args.split()[-1].startswith("/src"):
            *sources, dest = args.split()
            for src in sources:
                target = context / dest.lstrip("/")
                if dest.endswith("/"):
                    target = target / pathlib.Path(src).name
                target.parent.mkdir(parents=True, exist_ok=True)
                if (ROOT / src).is_dir():
                    shutil.copytree(ROOT / src, target, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
                else:
                    shutil.copy(ROOT / src, target)
    run = next(args for instr, args in build if instr == "RUN" and args.startswith("rta-install "))
    src, wheels, venv, cache = (tmp_path / a.lstrip("/") if a != "/src" else context / "src"
                                for a in shlex.split(run)[1:])
    site = next(p for p in map(pathlib.Path, sys.path) if p.name == "site-packages" and (p / "jax").is_dir())
    env = dict(os.environ, PYTHON=sys.executable, RTA_PIP_INSTALL="--no-deps --no-index", RTA_DEPS_SITE=str(site))
    t0 = time.monotonic()
    done = subprocess.run(["sh", str(DOCKER / "install.sh"), str(src), str(wheels), str(venv), str(cache)],
                          capture_output=True, text=True, timeout=600, env=env)
    install_s = time.monotonic() - t0
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    assert sorted(p.name for p in wheels.iterdir()) == ["rta_service-0.1.0-py3-none-any.whl"]
    assert sorted(p.name for p in (cache / "fmu").glob("*.fmu")) == ["cwh-fmi3.fmu", "cwh.fmu"]
    # where each package resolves, found as an import finds it but without running it (importing
    # rta_service imports JAX, seconds): every rta-service command below imports both (its parser)
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import importlib.util as u; "
                            "print(u.find_spec('rta_service').origin); print(u.find_spec('rta_mavlink').origin)"],
                           capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert where.returncode == 0, where.stderr
    assert all(line.startswith(str(venv)) for line in where.stdout.split()), where.stdout  # the wheel, not the repo
    port = free_port()
    serve = subprocess.Popen([str(venv / "bin" / "rta-service"), "serve", "--scenario",
                              "rta_service.service.demo:make_scenario", "--filter-kind", "demo", "--listen", ep(port)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                             env=dict(os.environ, RTA_SERVICE_CACHE=str(cache), JAX_PLATFORMS="cpu"))
    try:
        health = subprocess.run([str(venv / "bin" / "rta-service"), "health", "--connect", ep(port), "--timeout", "60"],
                                capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert health.returncode == 0, health.stderr
        assert json.loads(health.stdout)["agents"] == ["agent1", "agent2", "agent3"]
    finally:
        serve.terminate()
        out, err = serve.communicate(timeout=30)
    assert serve.returncode == 0, err[-2000:]
    print(f"install steps: {install_s:.1f} s")
