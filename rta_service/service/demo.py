"""A small self-contained scenario for service tests, demos and benchmarks.

``N`` agents in the plane, each a single integrator ``(px, py)`` with
velocity control ``u = (ux, uy)``, ``|u_k| <= u_max``, and one shared entry,
the wall position ``p_max``; every agent must keep ``px <= p_max``. Full
state: ``[px_1, py_1, ..., px_N, py_N, p_max]``. The barrier ``h = p_max - px``
with ``ux <= alpha h`` is exactly invariant in discrete time for
``alpha dt < 1``, so a closed loop has no violations.

Filter kinds: ``"explicit_asif"`` is the core library's ExplicitASIF;
``"demo"`` is a numpy-only filter that latches (``active`` shows
``"latched"``) after its first intervention until reset, so tests can see
per-agent filter state survive between requests, and raises when
``u_des[0] == FAULT_TRIGGER`` (the service's internal_error path). Load it
with ``--scenario rta_service.service.demo:make_scenario``.

The scenario names its state and control entries and their units (``state_names``,
``state_units``, ``control_names``, ``control_units``), which the status reply's ``layout``
passes on; the demo filter states its bounds (``system``), constraint and row names like the
library's filters do.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

try:
    from rta_service import InvalidInputError as _InvalidInput  # type: ignore[attr-defined]
except ImportError:  # the core library may not be importable yet
    class _InvalidInput(ValueError):
        pass

FAULT_TRIGGER = 1234.5

@dataclass(frozen=True)
class DemoBounds:
    """The part of a library ``System`` the service reads: the control bounds."""

    control_lower: np.ndarray
    control_upper: np.ndarray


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
    def __init__(self, index: int, state_dim: int, u_max: float = 1.0, alpha: float = 2.0):
        self.index = index
        self.state_dim = state_dim
        self.u_max = u_max
        self.alpha = alpha
        self.latched = False
        self.system = DemoBounds(np.full(2, -u_max), np.full(2, u_max))
        self.constraint_names = ("wall",)
        self.row_labels = ("wall", "latched")  # what ``active`` may name

    def reset(self):
        self.latched = False

    def warmup(self, x, u_des, dt):
        return None

    def filter(self, x, u_des, dt) -> DemoResult:
        x = np.asarray(x, dtype=np.float64)
        u_des = np.asarray(u_des, dtype=np.float64)
        if x.shape != (self.state_dim,) or u_des.shape != (2,):
            raise _InvalidInput(f"expected x of shape ({self.state_dim},) and u_des of shape (2,)")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u_des))):
            raise _InvalidInput("non-finite input")
        if u_des[0] == FAULT_TRIGGER:
            raise RuntimeError("demo filter fault injected")
        h = float(x[-1] - x[2 * self.index])
        u = np.clip(u_des, -self.u_max, self.u_max)
        u[0] = min(u[0], self.alpha * h)
        intervening = bool(np.max(np.abs(u - u_des)) > 1e-9)
        if intervening:
            self.latched = True
        active = ("wall",) if u[0] < min(u_des[0], self.u_max) else ()
        if self.latched:
            active = active + ("latched",)
        return DemoResult(u, intervening, active, {"wall": h}, {"wall": h})


@dataclass
class DemoScenario:
    n_agents: int = 3
    p_max: float = 10.0
    u_max: float = 1.0
    dt: float = 0.05
    name: str = "demo_plane"
    agents: list = field(init=False)
    state_dim: int = field(init=False)
    control_dim: int = 2
    agent_slices: dict = field(init=False)
    shared_slice: slice = field(init=False)
    state_names: list = field(init=False)
    state_units: list = field(init=False)
    control_names: tuple = ("ux", "uy")
    control_units: tuple = ("m/s", "m/s")

    def __post_init__(self):
        self.agents = [f"agent{i + 1}" for i in range(self.n_agents)]
        self.state_dim = 2 * self.n_agents + 1
        self.agent_slices = {a: slice(2 * i, 2 * i + 2) for i, a in enumerate(self.agents)}
        self.shared_slice = slice(2 * self.n_agents, 2 * self.n_agents + 1)
        self.state_names = [f"{a}.{c}" for a in self.agents for c in ("px", "py")] + ["p_max"]
        self.state_units = ["m"] * self.state_dim

    def make_filter(self, agent: str, kind: str = "explicit_asif", **opts):
        i = self.agents.index(agent)
        alpha = float(opts.pop("alpha", 2.0))
        if kind == "demo":
            return DemoFilter(i, self.state_dim, u_max=self.u_max, alpha=alpha)
        if kind != "explicit_asif":
            raise ValueError(f"demo scenario has no filter kind {kind!r}")
        from rta_service import Constraint, ExplicitASIF, LinearSystem

        n = self.state_dim
        B = np.zeros((n, 2))
        B[2 * i, 0] = B[2 * i + 1, 1] = 1.0
        system = LinearSystem(np.zeros((n, n)), B, u_min=[-self.u_max] * 2, u_max=[self.u_max] * 2)
        wall = Constraint("wall", lambda x, p: x[-1] - x[2 * i], alpha=alpha)
        return ExplicitASIF(system, [wall], **opts)

    def fail_safe(self, agent: str, x) -> np.ndarray:
        return np.zeros(self.control_dim)

    def initial_state(self) -> np.ndarray:
        x = np.zeros(self.state_dim)
        x[0 : 2 * self.n_agents : 2] = -np.arange(self.n_agents, dtype=float)
        x[1 : 2 * self.n_agents : 2] = np.arange(self.n_agents, dtype=float)
        x[-1] = self.p_max
        return x

    def primary(self, agent: str, x, t) -> np.ndarray:
        i = self.agents.index(agent)
        goal = np.array([self.p_max + 2.0, 3.0 * np.sin(0.5 * t + i)])
        return np.clip(0.8 * (goal - x[2 * i : 2 * i + 2]), -2 * self.u_max, 2 * self.u_max)

    def plant_step(self, x, u_all: dict, dt: float) -> np.ndarray:
        x = np.array(x, dtype=np.float64)
        for i, a in enumerate(self.agents):
            x[2 * i : 2 * i + 2] += np.asarray(u_all[a], dtype=np.float64).reshape(2) * dt
        return x

    def violations(self, x) -> int:
        return int(np.sum(x[0 : 2 * self.n_agents : 2] > x[-1] + 1e-9))


def make_scenario(n_agents: int = 3, **kw) -> DemoScenario:
    return DemoScenario(n_agents=int(n_agents), **kw)
