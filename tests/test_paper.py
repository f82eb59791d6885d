"""The paper's 5-deputy inspection, full 2000 s, scan mode: the reference run's numbers."""

import numpy as np
import pytest

from rta_service.sim import simulate_scan
from rta_service.zoo import get_scenario


def _chief_distance(res):
    P = res.xs[:, :30].reshape(-1, 5, 6)[:, :, :3]
    return np.linalg.norm(P, axis=2).min()


# measured here (after the velocity barriers report and enforce their own axis): min chief
# distance 10.0028 m / 10.8519 m (HOCBF), 9,960 of 10,000 deputy steps intervened in both;
# the reference run: about 10.0 / 10.85 m, 9,959 steps
@pytest.mark.parametrize("hocbf,expected", [(False, 10.0028), (True, 10.8519)])
def test_inspection_reproduces_reference(hocbf, expected):
    res = simulate_scan(get_scenario("inspection", hocbf=hocbf))
    s = res.summary()
    assert s["steps"] == 2000 and s["deputies"] == 5
    assert s["violations"] == 0, s["min_phi"]
    assert s["fallbacks"] == 0
    d = _chief_distance(res)
    assert d >= 10.0
    assert d == pytest.approx(expected, abs=0.001)
    assert d == pytest.approx(10.85 if hocbf else 10.0, abs=0.01)  # the reference run's figure
    # pinned as the README prints them: 10.003 m / 10.85 m, 9,960 interventions
    assert (round(d, 2) if hocbf else round(d, 3)) == (10.85 if hocbf else 10.003)
    # the reference run intervened on 9,959 of 10,000 deputy steps; this one on 9,960
    assert s["interventions"] == 9960
