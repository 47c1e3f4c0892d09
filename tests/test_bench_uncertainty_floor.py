"""bench_uncertainty's floor for the yaw's sharpness: what a bound that is exactly right would score,
against the closed form for equal bounds and the growth with their spread."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

from bench_uncertainty import gaussian_floor

pytestmark = pytest.mark.timeout(60)


def test_equal_bounds_give_the_normal_distributions_ratio():
    # 95 % two-sided quantile over the median of |z|: 1.959964 / 0.674490
    assert gaussian_floor(np.full(4000, 0.3)) == pytest.approx(1.959964 / 0.674490, rel=0.01)


def test_the_floor_grows_with_the_spread_of_the_bounds_and_ignores_their_scale():
    rng = np.random.default_rng(5)
    logs = rng.standard_normal(4000)
    floors = [gaussian_floor(np.exp(s * logs)) for s in (0.0, 0.5, 1.0)]
    assert floors[0] < floors[1] < floors[2]
    assert floors[1] == pytest.approx(3.06, abs=0.04)
    assert gaussian_floor(7.0 * np.exp(0.5 * logs)) == pytest.approx(floors[1], rel=1e-9)
