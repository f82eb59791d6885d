"""The paper's 5-deputy inspection, full 2000 s, scan mode: the reference run's numbers."""

import numpy as np
import pytest

from rta_service.sim import simulate_scan
from rta_service.zoo import get_scenario


def _chief_distance(res):
    P = res.xs[:, :30].reshape(-1, 5, 6)[:, :, :3]
    return np.linalg.norm(P, axis=2).min()


@pytest.mark.parametrize("hocbf,expected", [(False, 10.0), (True, 10.85)])
def test_inspection_reproduces_reference(hocbf, expected):
    res = simulate_scan(get_scenario("inspection", hocbf=hocbf))
    s = res.summary()
    assert s["steps"] == 2000 and s["deputies"] == 5
    assert s["violations"] == 0, s["min_phi"]
    assert s["fallbacks"] == 0
    d = _chief_distance(res)
    assert d >= 10.0
    assert d == pytest.approx(expected, abs=0.15)
    # the reference run intervened on 9,959 of 10,000 deputy steps
    assert 9800 <= s["interventions"] <= 10000
