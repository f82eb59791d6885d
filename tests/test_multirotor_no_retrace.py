"""The bridge's filter compiles once: the multirotor scenario's filter (the one every setpoint is
decided by) runs any state, command and period after its warm-up without compiling again.

At 50 Hz a retrace would be a decision of hundreds of milliseconds (a held vehicle). JAX reports every
compilation under ``jax.log_compiles()``; the test counts them over varied inputs, with a positive
control in the same capture (a fresh jitted function must be reported), so it cannot pass by not
seeing compilations at all."""

from __future__ import annotations

import logging

import jax
import numpy as np

from rta_service import registry


class _Compiles(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []

    def emit(self, record):
        msg = record.getMessage()
        if "ompil" in msg:  # "Compiling ..." / "Finished ... compilation"
            self.messages.append(msg)


def test_the_multirotor_filter_does_not_compile_again_for_new_inputs_or_periods():
    sc = registry.make_scenario("multirotor", n_vehicles=3, fence_box=[-100.0, 100.0, -100.0, 100.0],
                                alt_min=1.0, alt_max=50.0, speed_max=8.0)
    rta = sc.make_filter("uav1", kind="explicit_asif")
    x0 = np.asarray(sc.initial_state(), np.float64)
    rta.warmup(x0, np.zeros(3), 0.1)  # as the service's warm-up does, at another period than the bridge's
    handler = _Compiles()
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    rng = np.random.default_rng(16)
    try:
        with jax.log_compiles():
            for _ in range(60):
                x = x0 + rng.normal(0.0, 3.0, x0.shape)
                u = rng.uniform(-3.0, 3.0, 3)
                res = rta.filter(x, u, float(rng.uniform(0.005, 0.2)))
                assert np.all(np.isfinite(res.u))
            after_filter = list(handler.messages)
            jax.jit(lambda a: a * 2.0)(np.ones(7))  # the positive control
    finally:
        logger.removeHandler(handler)
    assert after_filter == [], after_filter[:3]
    assert len(handler.messages) > 0, "jax.log_compiles reported nothing for a fresh jit: the check is blind"
