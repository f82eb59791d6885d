"""A small self-contained scenario for service tests, demos and benchmarks.

``N`` agents on a line, each a double integrator ``[p, v]`` with
acceleration control, and one shared entry, the wall position ``p_max``.
Full state: ``[p_1, v_1, ..., p_N, v_N, p_max]``. The filter is an explicit
barrier on the braking distance; it latches (``active`` shows ``"latched"``)
after its first intervention until reset, so tests can see that per-agent
filter state survives between requests. It depends on numpy only, so the
service can be tested without the zoo. Load it with
``--scenario rta_service.service.demo:make_scenario``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

try:
    from rta_service import InvalidInputError as _InvalidInput  # type: ignore[attr-defined]
except ImportError:  # the core library may not be importable yet
    class _InvalidInput(ValueError):
        pass

FAULT_TRIGGER = 1234.5  # u_des[0] equal to this makes the demo filter raise (tests the internal_error path)


@dataclass
class DemoResult:
    u: np.ndarray
    intervening: bool
    active: tuple
    values: dict
    phi: dict
    status: str = "ok"
    fallback: str | None = None


class DemoFilter:
    def __init__(self, index: int, state_dim: int, a_max: float = 1.0, gain: float = 4.0):
        self.index = index
        self.state_dim = state_dim
        self.a_max = a_max
        self.gain = gain
        self.latched = False
        self.calls = 0

    def reset(self):
        self.latched = False
        self.calls = 0

    def warmup(self, x, u_des, dt):
        return None

    def filter(self, x, u_des, dt) -> DemoResult:
        x = np.asarray(x, dtype=np.float64)
        u_des = np.asarray(u_des, dtype=np.float64)
        if x.shape != (self.state_dim,) or u_des.shape != (1,):
            raise _InvalidInput(f"expected x of shape ({self.state_dim},) and u_des of shape (1,)")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u_des))):
            raise _InvalidInput("non-finite input")
        if u_des[0] == FAULT_TRIGGER:
            raise RuntimeError("demo filter fault injected")
        self.calls += 1
        p, v = x[2 * self.index], x[2 * self.index + 1]
        p_max = x[-1]
        gap = max(p_max - p, 0.0)
        h = p_max - p - v * abs(v) / (2 * self.a_max)
        u_bound = float(np.clip(self.gain * (np.sqrt(2 * self.a_max * gap) - v), -self.a_max, self.a_max))
        u = min(float(u_des[0]), u_bound)
        intervening = u < float(u_des[0])
        if intervening:
            self.latched = True
        active = ("braking",) if intervening else ()
        if self.latched:
            active = active + ("latched",)
        return DemoResult(np.array([u]), intervening, active, {"braking": float(h)}, {"braking": float(u_bound - u)})


@dataclass
class DemoScenario:
    n_agents: int = 3
    p_max: float = 10.0
    a_max: float = 1.0
    dt: float = 0.05
    name: str = "demo_line"
    agents: list = field(init=False)
    state_dim: int = field(init=False)
    control_dim: int = 1
    agent_slices: dict = field(init=False)
    shared_slice: slice = field(init=False)

    def __post_init__(self):
        self.agents = [f"agent{i + 1}" for i in range(self.n_agents)]
        self.state_dim = 2 * self.n_agents + 1
        self.agent_slices = {a: slice(2 * i, 2 * i + 2) for i, a in enumerate(self.agents)}
        self.shared_slice = slice(2 * self.n_agents, 2 * self.n_agents + 1)

    def make_filter(self, agent: str, kind: str = "explicit_asif", **opts):
        if kind not in ("explicit_asif", "demo"):
            raise ValueError(f"demo scenario has no filter kind {kind!r}")
        return DemoFilter(self.agents.index(agent), self.state_dim, a_max=self.a_max, **opts)

    def fail_safe(self, agent: str, x) -> np.ndarray:
        return np.zeros(self.control_dim)

    def initial_state(self) -> np.ndarray:
        x = np.zeros(self.state_dim)
        x[0 : 2 * self.n_agents : 2] = -np.arange(self.n_agents, dtype=float)
        x[-1] = self.p_max
        return x

    def primary(self, agent: str, x, t) -> np.ndarray:
        i = self.agents.index(agent)
        p, v = x[2 * i], x[2 * i + 1]
        return np.array([float(np.clip(0.8 * (self.p_max + 2.0 - p) - 1.0 * v, -2 * self.a_max, 2 * self.a_max))])

    def plant_step(self, x, u_all: dict, dt: float) -> np.ndarray:
        x = np.array(x, dtype=np.float64)
        for i, a in enumerate(self.agents):
            u = float(np.asarray(u_all[a]).ravel()[0])
            p, v = x[2 * i], x[2 * i + 1]
            x[2 * i] = p + v * dt + 0.5 * u * dt * dt
            x[2 * i + 1] = v + u * dt
        return x


def make_scenario(n_agents: int = 3, **kw) -> DemoScenario:
    return DemoScenario(n_agents=int(n_agents), **kw)
