"""Service configuration: a TOML file (stdlib ``tomllib``) plus CLI overrides.

Every key is checked at start-up; an error names the offending key, e.g.
``config error at 'agents.deadlines.deputy9': unknown agent``. Example::

    [service]
    name = "rta"                 # key prefix rta/<name>/...
    warmup = true
    watchdog_period = 0.01       # s; how often stale agents are checked
    spin_us = 0                  # µs the deciding thread busy-polls for the next request (0: off;
                                 # 1500 for a 1 kHz loop: faster, about a core busy while it runs)

    [scenario]
    name = "inspection"          # a zoo name, or
    # factory = "mypkg.mod:make" # a module:function returning a scenario
    options = { n_deputies = 5 }

    [filter]
    kind = "explicit_asif"
    options = {}
    # factory = "mypkg.safety:make"  # instead of [scenario] and kind: serve the filters make(**options)
    #                                # returns (docs/tutorial.md; options are its keyword arguments)

    [agents]
    names = ["deputy1", "deputy2"]   # default: all of the scenario's agents
    deadline = 0.5                   # s, default state deadline (watchdog, and every state part)
    deadlines = { deputy1 = 0.2 }    # per served agent: its own part (watchdog)
    part_deadlines = { deputy2 = 1.0, shared = 2.0 }   # per state part used by a decision
                                     # (any scenario agent's part, or "shared"); default: the
                                     # agent's entry in deadlines, else deadline

    [fail_safe]
    kind = "scenario"            # "scenario" (Scenario.fail_safe) or "zero"

    [zenoh]
    mode = "peer"                # "peer" or "client"
    listen = ["tcp/127.0.0.1:7447"]
    connect = []
    multicast_scouting = false
    connect_timeout_ms = -1      # client mode: wait for a router (-1 = forever)
    lease_ms = 1000              # a silent (hung, stopped, cut-off) session is dropped after this
    keep_alive = 4               # keep-alive messages per lease (one every lease_ms / keep_alive)
    # extra = { "transport/unicast/lowlatency" = false }   # raw json5 keys
    # config_file = "/etc/rta/zenoh-service.json5"  # a Zenoh json5 config (TLS, user/password,
    #                          # access_control) as the base; the keys above are set over it

    [audit]                      # the decision audit log (docs/audit.md); off unless path is set
    path = "/var/log/rta/audit.log"
    max_bytes = 67108864         # rotate when the current file would grow beyond this
    keep = 8                     # files kept in all (the current one included)
    flush_records = 256          # write a block once this many records are pending ...
    flush_ms = 50                # ... or this long after the last write, whichever comes first
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field
from typing import Any

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
# The Zenoh link lease this session announces: a peer that hears nothing from it for this long
# (no data, no keep-alive: the process is stopped, hung or cut off) drops it, with its queryables
# and liveliness token. Zenoh's own default is 10 s, far too long for a control loop; 1 s with 4
# keep-alives per lease never expired spuriously on loopback in our runs (docs/operations.md).
DEFAULT_LEASE_MS = 1000
DEFAULT_KEEP_ALIVE = 4
LEASE_MS_RANGE = (100, 600_000)  # below 100 ms a scheduling hiccup can cost the link; above, 10 min
KEEP_ALIVE_RANGE = (1, 10)  # keep-alives per lease (Zenoh's advice: 4, i.e. a link fails after 3.5 silent intervals)
ZENOH_LEASE_KEY = "transport/link/tx/lease"  # the zenoh config keys (eclipse-zenoh 1.x, DEFAULT_CONFIG.json5)
ZENOH_KEEP_ALIVE_KEY = "transport/link/tx/keep_alive"
SHARED_PART = "shared"  # the name of the shared state entries (Scenario.shared_slice) as a part
FILTER_FACTORY_PREFIX = "filter:"  # ServiceConfig.scenario "filter:pkg.mod:make": a filter factory (filter_source.py)
FILTER_FACTORY_KIND = "factory"  # ServiceConfig.filter_kind while a filter factory is served


class ConfigError(ValueError):
    def __init__(self, key: str, message: str):
        super().__init__(f"config error at {key!r}: {message}")
        self.key = key


@dataclass
class ZenohSettings:
    mode: str = "peer"
    listen: list[str] = field(default_factory=lambda: [DEFAULT_LISTEN])
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    connect_timeout_ms: int = -1
    lease_ms: int = DEFAULT_LEASE_MS
    keep_alive: int = DEFAULT_KEEP_ALIVE
    extra: dict[str, Any] = field(default_factory=dict)
    config_file: str | None = None  # a Zenoh json5 config file: the base the keys above are set over


# [service] spin_us: the deciding thread's busy-poll window (spin_wait.py); bounded so that a
# mistyped value cannot keep a core busy for long after the last request
SPIN_US_RANGE = (0, 100_000)
AUDIT_MAX_BYTES_RANGE = (4096, 2**40)  # bytes per audit file
AUDIT_KEEP_RANGE = (1, 10_000)  # audit files kept in all, the current one included
AUDIT_FLUSH_RECORDS_RANGE = (1, 65_536)  # records per block
AUDIT_FLUSH_MS_RANGE = (1, 60_000)  # ms between blocks at most


@dataclass
class AuditSettings:
    """The decision audit log (docs/audit.md): off while ``path`` is None."""

    path: str | None = None
    max_bytes: int = 64 * 2**20
    keep: int = 8
    flush_records: int = 256
    flush_ms: int = 50


def check_audit_int(key: str, name: str, v) -> int:
    """One of the audit log's integer settings (``name``: max_bytes, keep, flush_records, flush_ms), in its range."""
    ranges = {"max_bytes": AUDIT_MAX_BYTES_RANGE, "keep": AUDIT_KEEP_RANGE,
              "flush_records": AUDIT_FLUSH_RECORDS_RANGE, "flush_ms": AUDIT_FLUSH_MS_RANGE}
    return _int_in(key, v, ranges[name])


@dataclass
class ServiceConfig:
    name: str = "rta"
    scenario: str | None = None  # zoo name or module:function
    scenario_options: dict[str, Any] = field(default_factory=dict)
    filter_kind: str = "explicit_asif"
    filter_options: dict[str, Any] = field(default_factory=dict)
    agents: list[str] | None = None  # None: all of the scenario's
    deadline: float = 0.5
    deadlines: dict[str, float] = field(default_factory=dict)
    part_deadlines: dict[str, float] = field(default_factory=dict)  # state part -> s (agents, "shared")
    fail_safe: str = "scenario"
    warmup: bool = True
    watchdog_period: float = 0.01
    spin_us: int = 0  # the deciding thread busy-polls this long for the next request (0: it blocks)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    audit: AuditSettings = field(default_factory=AuditSettings)

    def deadline_for(self, agent: str) -> float:
        return float(self.deadlines.get(agent, self.deadline))

    def part_deadline(self, part: str) -> float:
        """Deadline of a state part (an agent's slice, or ``"shared"``) when a decision uses it."""
        if part in self.part_deadlines:
            return float(self.part_deadlines[part])
        return float(self.deadlines.get(part, self.deadline))


_SECTIONS = {
    "service": {"name", "warmup", "watchdog_period", "spin_us"},
    "scenario": {"name", "factory", "options"},
    "filter": {"kind", "options", "factory"},
    "agents": {"names", "deadline", "deadlines", "part_deadlines"},
    "fail_safe": {"kind"},
    "zenoh": {"mode", "listen", "connect", "multicast_scouting", "connect_timeout_ms", "lease_ms", "keep_alive", "extra",
              "config_file"},
    "audit": {"path", "max_bytes", "keep", "flush_records", "flush_ms"},
}


def _str(key, v) -> str:
    if not isinstance(v, str) or not v:
        raise ConfigError(key, f"must be a non-empty string, got {v!r}")
    return v


def _pos(key, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ConfigError(key, f"must be a positive number, got {v!r}")
    return float(v)


def _strlist(key, v) -> list[str]:
    if not isinstance(v, list) or not all(isinstance(e, str) and e for e in v):
        raise ConfigError(key, f"must be a list of strings, got {v!r}")
    return list(v)


def _table(key, v) -> dict:
    if not isinstance(v, dict):
        raise ConfigError(key, f"must be a table, got {v!r}")
    return dict(v)


def check_service_name(key: str, name: str) -> str:
    _str(key, name)
    if any(c in name for c in "/*$?#") or name.strip() != name:
        raise ConfigError(key, f"must be a single key-expression chunk (no '/', '*', '$', '?', '#'), got {name!r}")
    return name


def check_endpoint(key: str, ep: str) -> str:
    if "/" not in ep or ep.split("/", 1)[0] not in ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws"):
        raise ConfigError(key, f"not a Zenoh endpoint like 'tcp/127.0.0.1:7447': {ep!r}")
    return ep


def _int_in(key: str, v, bounds: tuple[int, int], unit: str = "") -> int:
    lo, hi = bounds
    if type(v) is not int or not lo <= v <= hi:  # type(): a bool or float is refused, not truncated
        raise ConfigError(key, f"must be an integer from {lo} to {hi}{unit}, got {v!r}")
    return v


def check_lease_ms(key: str, v) -> int:
    """The Zenoh link lease in ms: an integer in :data:`LEASE_MS_RANGE`."""
    return _int_in(key, v, LEASE_MS_RANGE, " (milliseconds)")


def check_spin_us(key: str, v) -> int:
    """The deciding thread's busy-poll window in µs: an integer in :data:`SPIN_US_RANGE` (0: off)."""
    return _int_in(key, v, SPIN_US_RANGE, " (microseconds; 0: off)")


def check_keep_alive(key: str, v) -> int:
    """Keep-alive messages per lease: an integer in :data:`KEEP_ALIVE_RANGE`."""
    return _int_in(key, v, KEEP_ALIVE_RANGE, " (keep-alive messages per lease)")


def from_dict(data: dict[str, Any], base: ServiceConfig | None = None) -> ServiceConfig:
    """Build a config from a parsed TOML document; raises ConfigError."""
    cfg = base or ServiceConfig()
    for section, body in data.items():
        if section not in _SECTIONS:
            raise ConfigError(section, f"unknown section (known: {', '.join(sorted(_SECTIONS))})")
        body = _table(section, body)
        for k in body:
            if k not in _SECTIONS[section]:
                raise ConfigError(f"{section}.{k}", f"unknown key (known: {', '.join(sorted(_SECTIONS[section]))})")
    s = data.get("service", {})
    if "name" in s:
        cfg.name = check_service_name("service.name", s["name"])
    if "warmup" in s:
        if not isinstance(s["warmup"], bool):
            raise ConfigError("service.warmup", "must be true or false")
        cfg.warmup = s["warmup"]
    if "watchdog_period" in s:
        cfg.watchdog_period = _pos("service.watchdog_period", s["watchdog_period"])
    if "spin_us" in s:
        cfg.spin_us = check_spin_us("service.spin_us", s["spin_us"])
    sc = data.get("scenario", {})
    if "name" in sc and "factory" in sc:
        raise ConfigError("scenario.factory", "give either scenario.name or scenario.factory, not both")
    if "name" in sc:
        cfg.scenario = _str("scenario.name", sc["name"])
    if "factory" in sc:
        f = _str("scenario.factory", sc["factory"])
        if ":" not in f:
            raise ConfigError("scenario.factory", f"must be 'package.module:function', got {f!r}")
        cfg.scenario = f
    if "options" in sc:
        cfg.scenario_options = _table("scenario.options", sc["options"])
    fl = data.get("filter", {})
    if "factory" in fl:  # serve a user's filters (filter_source.py): the factory stands for the scenario
        f = _str("filter.factory", fl["factory"])
        if ":" not in f:
            raise ConfigError("filter.factory", f"must be 'package.module:function', got {f!r}")
        if sc or "kind" in fl:
            raise ConfigError("filter.factory", "the factory's filters are served as they are: "
                                                "give no [scenario] and no filter.kind with it")
        cfg.scenario, cfg.filter_kind = FILTER_FACTORY_PREFIX + f, FILTER_FACTORY_KIND
        cfg.scenario_options = _table("filter.options", fl.get("options", {}))  # the factory's keyword arguments
    else:
        if "kind" in fl:
            cfg.filter_kind = _str("filter.kind", fl["kind"])
        if "options" in fl:
            cfg.filter_options = _table("filter.options", fl["options"])
    ag = data.get("agents", {})
    if "names" in ag:
        cfg.agents = _strlist("agents.names", ag["names"])
        if not cfg.agents:
            raise ConfigError("agents.names", "must name at least one agent")
        if len(set(cfg.agents)) != len(cfg.agents):
            raise ConfigError("agents.names", "names an agent twice")
    if "deadline" in ag:
        cfg.deadline = _pos("agents.deadline", ag["deadline"])
    if "deadlines" in ag:
        for a, v in _table("agents.deadlines", ag["deadlines"]).items():
            cfg.deadlines[a] = _pos(f"agents.deadlines.{a}", v)
    if "part_deadlines" in ag:
        for a, v in _table("agents.part_deadlines", ag["part_deadlines"]).items():
            cfg.part_deadlines[a] = _pos(f"agents.part_deadlines.{a}", v)
    fs = data.get("fail_safe", {})
    if "kind" in fs:
        if fs["kind"] not in ("scenario", "zero"):
            raise ConfigError("fail_safe.kind", f"must be 'scenario' or 'zero', got {fs['kind']!r}")
        cfg.fail_safe = fs["kind"]
    z = data.get("zenoh", {})
    if "mode" in z:
        if z["mode"] not in ("peer", "client"):
            raise ConfigError("zenoh.mode", f"must be 'peer' or 'client', got {z['mode']!r}")
        cfg.zenoh.mode = z["mode"]
    for k in ("listen", "connect"):
        if k in z:
            eps = _strlist(f"zenoh.{k}", z[k])
            for i, ep in enumerate(eps):
                check_endpoint(f"zenoh.{k}[{i}]", ep)
            setattr(cfg.zenoh, k, eps)
    if "multicast_scouting" in z:
        if not isinstance(z["multicast_scouting"], bool):
            raise ConfigError("zenoh.multicast_scouting", "must be true or false")
        cfg.zenoh.multicast_scouting = z["multicast_scouting"]
    if "connect_timeout_ms" in z:
        v = z["connect_timeout_ms"]
        if type(v) is not int or (v < 0 and v != -1):
            raise ConfigError("zenoh.connect_timeout_ms", f"must be an integer >= 0 or -1, got {v!r}")
        cfg.zenoh.connect_timeout_ms = v
    if "lease_ms" in z:
        cfg.zenoh.lease_ms = check_lease_ms("zenoh.lease_ms", z["lease_ms"])
    if "keep_alive" in z:
        cfg.zenoh.keep_alive = check_keep_alive("zenoh.keep_alive", z["keep_alive"])
    if "config_file" in z:
        cfg.zenoh.config_file = _str("zenoh.config_file", z["config_file"])
    if "extra" in z:
        cfg.zenoh.extra = _table("zenoh.extra", z["extra"])
        for k, own in ((ZENOH_LEASE_KEY, "lease_ms"), (ZENOH_KEEP_ALIVE_KEY, "keep_alive")):
            if k.strip("/") in (e.strip("/") for e in cfg.zenoh.extra):  # one way to set it, checked
                raise ConfigError(f"zenoh.extra.{k}", f"set it with zenoh.{own} (checked), not in extra")
    au = data.get("audit", {})
    if "path" in au:
        cfg.audit.path = _str("audit.path", au["path"])
    for k in ("max_bytes", "keep", "flush_records", "flush_ms"):
        if k in au:
            setattr(cfg.audit, k, check_audit_int(f"audit.{k}", k, au[k]))
    return cfg


def load(path: str, base: ServiceConfig | None = None) -> ServiceConfig:
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("--config", f"no such file {path!r}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("--config", f"{path}: invalid TOML: {exc}") from None
    return from_dict(data, base)


def check_against_scenario(cfg: ServiceConfig, scenario) -> list[str]:
    """Resolve the agent list against the scenario; raises ConfigError."""
    known = list(scenario.agents)
    agents = list(cfg.agents) if cfg.agents is not None else known
    for i, a in enumerate(agents):
        if a not in known:
            raise ConfigError(f"agents.names[{i}]", f"unknown agent {a!r} (scenario {scenario.name!r} has {', '.join(known)})")
    kinds = getattr(scenario, "kinds", None)  # a zoo scenario's: the registered kinds (rta_service.registry)
    if kinds is not None and cfg.filter_kind not in kinds:
        raise ConfigError("filter.kind", f"scenario {scenario.name!r} offers filter kinds {', '.join(kinds)}, "
                                         f"not {cfg.filter_kind!r}")
    for a in cfg.deadlines:
        if a not in agents:
            raise ConfigError(f"agents.deadlines.{a}", f"unknown agent {a!r}")
    if SHARED_PART in known:
        raise ConfigError("scenario", f"an agent may not be named {SHARED_PART!r} (the shared state part's name)")
    if "team" in known:  # rta/<svc>/team/filter is the team request's key (docs/protocol.md)
        raise ConfigError("scenario", "an agent may not be named 'team' (rta/<svc>/team/filter is the team request)")
    for a in cfg.part_deadlines:
        if a not in known and a != SHARED_PART:
            raise ConfigError(f"agents.part_deadlines.{a}",
                              f"unknown state part {a!r} (parts: {', '.join(known + [SHARED_PART])})")
    return agents


def apply_lease(c, lease_ms: int, keep_alive: int = DEFAULT_KEEP_ALIVE) -> None:
    """Set the link lease and keep-alive count on a ``zenoh.Config`` (every session we open: service,
    router, client). The lease is the one this session *announces*: the other end drops it after
    ``lease_ms`` of silence, so it is the stopped side's setting that bounds its detection."""
    c.insert_json5(ZENOH_LEASE_KEY, str(int(lease_ms)))
    c.insert_json5(ZENOH_KEEP_ALIVE_KEY, str(int(keep_alive)))


def zenoh_file_config(key: str, path: str):
    """A ``zenoh.Config`` read from the json5 file ``path`` (Zenoh checks every key in it); a missing or
    invalid file is a ConfigError at ``key`` naming the file. The file is data: nothing in it is run."""
    import zenoh

    if not os.path.isfile(path):
        raise ConfigError(key, f"no such Zenoh config file {path!r}")
    try:
        return zenoh.Config.from_file(path)
    except Exception as exc:  # noqa: BLE001 - zenoh's own message names the bad key
        raise ConfigError(key, f"{path}: not a valid Zenoh config: {exc}") from None


def zenoh_config(z: ZenohSettings, mode: str | None = None):
    """A ``zenoh.Config`` from the settings (imported lazily): ``config_file`` as the base (TLS, user/password,
    access control), the settings' own keys set over it."""
    import json

    import zenoh

    c = zenoh_file_config("zenoh.config_file", z.config_file) if z.config_file else zenoh.Config()
    m = mode or z.mode
    c.insert_json5("mode", json.dumps(m))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(z.multicast_scouting)))
    if z.listen and m != "client":
        c.insert_json5("listen/endpoints", json.dumps(list(z.listen)))
    if z.connect:
        c.insert_json5("connect/endpoints", json.dumps(list(z.connect)))
    if m == "client":
        c.insert_json5("connect/timeout_ms", json.dumps(int(z.connect_timeout_ms)))
        c.insert_json5("connect/exit_on_failure", "false")
    apply_lease(c, z.lease_ms, z.keep_alive)
    for k, v in z.extra.items():
        try:
            c.insert_json5(k, json.dumps(v))
        except Exception as exc:  # noqa: BLE001
            raise ConfigError(f"zenoh.extra.{k}", str(exc)) from None
    return c
