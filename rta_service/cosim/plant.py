"""A scenario's plant made of FMU instances: one FMU per agent, the shared state in Python.

Each agent's slice of the full state is the state of its own FMU instance
(configured by variable names, like :class:`~rta_service.fmu.FMUPropagator`);
the shared part (the inspection's sun angle ``θ_sun``) does not depend on the
controls and advances by the scenario's exact drift in numpy.

Alongside the truth, every :meth:`FMUScenarioPlant.step` also records the
scenario's own model prediction (``Scenario.plant_step``, the exact ZOH of the
model the filters use) so a run can report the per-step model mismatch.
"""

from __future__ import annotations

import numpy as np

from rta_service.fmu import CWH_INPUTS, CWH_STATE, FMUError, FMUNonFiniteError, FMUPlant, build_fmu


class FMUScenarioPlant:
    """The truth model of a scenario: ``len(scenario.agents)`` FMU instances.

    Args:
        scenario: a zoo scenario (``agents``, ``agent_slices``, ``shared_slice``,
            ``plant_step``, ``initial_state``).
        fmu: the ``.fmu`` path (default: the bundled CWH FMU, built if needed).
        state, inputs: variable names (default: the CWH FMU's; ``None``:
            discovered from the FMU's model description).
        parameters: FMU parameters for every instance (default ``m=12``,
            ``n=0.001027`` for the CWH FMU).
        mode: ``FMUPropagator`` mode.
        mapping: a :class:`~rta_service.cosim.mapping.FMUMapping` (its state,
            inputs and parameters replace the three arguments above).

    The FMU's state must have as many components as an agent's slice of the
    scenario state, in the scenario's order, and as many inputs as the
    scenario has controls per agent; otherwise :class:`FMUError` (naming both).
    """

    def __init__(self, scenario, fmu=None, *, state=tuple(CWH_STATE), inputs=tuple(CWH_INPUTS), parameters=None,
                 mode: str = "auto", mapping=None):
        self.scenario = scenario
        self.path = build_fmu() if fmu is None else fmu
        if mapping is not None:
            state, inputs, parameters = mapping.state, mapping.inputs, dict(mapping.parameters)
        state = None if state is None else list(state)
        inputs = None if inputs is None else list(inputs)
        if parameters is None:
            parameters = {"m": 12.0, "n": 0.001027} if state == CWH_STATE else {}
        self.parameters = dict(parameters)
        x0 = np.asarray(scenario.initial_state(), np.float64)
        self.n = x0.size
        self.agents = list(scenario.agents)
        self.slices = [scenario.agent_slices[a] for a in self.agents]
        self.shared = scenario.shared_slice
        self.plants: list[FMUPlant] = []
        try:
            for a, s in zip(self.agents, self.slices):
                k = len(range(*s.indices(self.n)))
                plant = FMUPlant(self.path, state=state, inputs=inputs, parameters=self.parameters, mode=mode,
                                 x0=None, instance_name=a)
                self.plants.append(plant)
                if plant.n != k:
                    raise FMUError(f"agent {a!r} has {k} states in scenario {scenario.name!r}, the FMU state has "
                                   f"{plant.n} ({', '.join(plant.state_names)}); map the FMU's variables onto the "
                                   "scenario's state (cosim: --fmu-state / --fmu-map)")
                if int(scenario.control_dim) != plant.m:
                    raise FMUError(f"scenario {scenario.name!r} has {scenario.control_dim} controls per agent, the FMU "
                                   f"inputs are {plant.m} ({', '.join(plant.input_names)}); map the FMU's variables "
                                   "onto the scenario's inputs (cosim: --fmu-inputs / --fmu-map)")
                plant.reset(x0[s])
        except BaseException:
            self.close()
            raise
        self.state_names = self.plants[0].state_names if self.plants else []
        self.input_names = self.plants[0].input_names if self.plants else []
        self.x = x0.copy()
        self.t = 0.0
        self.prediction_error: list[np.ndarray] = []  # per step: |truth − model| (n,)

    def reset(self, x0=None) -> np.ndarray:
        x0 = np.asarray(self.scenario.initial_state() if x0 is None else x0, np.float64)
        if x0.shape != (self.n,) or not np.isfinite(x0).all():
            raise FMUNonFiniteError(f"reset to a non-finite state (or not of shape ({self.n},)): {x0.tolist()}")
        for p, s in zip(self.plants, self.slices):
            p.reset(x0[s])
        self.x, self.t = x0.copy(), 0.0
        self.prediction_error.clear()
        return self.x.copy()

    def step(self, u_all: dict, dt: float) -> np.ndarray:
        """Advance every FMU by ``dt`` under its agent's command; returns the new full state.

        A step that is not finite (an FMU that reports OK with NaN/inf, or a
        non-finite shared part) raises :class:`~rta_service.fmu.FMUNonFiniteError`
        and leaves ``x`` / ``t`` at the last finite state.
        """
        model = self.scenario.plant_step(self.x, u_all, dt)
        x = np.array(model, np.float64)  # the shared part: the model's exact drift (it has no inputs)
        for a, p, s in zip(self.agents, self.plants, self.slices):
            x[s] = p.advance(np.asarray(u_all[a], np.float64), dt)
        if x.shape != (self.n,) or not np.isfinite(x).all():
            bad = np.flatnonzero(~np.isfinite(x)).tolist() if x.shape == (self.n,) else f"shape {x.shape}"
            raise FMUNonFiniteError(f"plant step at t={self.t}: non-finite state (indices {bad}); "
                                    "the plant stays at its last finite state")
        self.prediction_error.append(np.abs(x - model))
        self.x, self.t = x, self.t + float(dt)
        return x.copy()

    def close(self) -> None:
        for p in self.plants:
            try:
                p.close()
            except Exception:  # noqa: BLE001
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
