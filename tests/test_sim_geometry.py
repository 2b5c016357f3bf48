"""Property tests for the sim's geometry helpers (hypothesis)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from services.sim.config import make_config
from services.sim.metrics import cpa_distance
from services.sim.world import CoverageStencil, wrap_angle

coord = st.floats(-100, 100, allow_nan=False)
CFG = make_config("simple")
STENCIL = CoverageStencil(CFG)


@given(st.floats(-50, 50, allow_nan=False))
def test_wrap_angle_lands_in_range_and_keeps_direction(a):
    w = wrap_angle(np.array(a))
    assert -np.pi <= w < np.pi
    assert np.isclose(np.cos(w), np.cos(a), atol=1e-9) and np.isclose(np.sin(w), np.sin(a), atol=1e-9)


@given(coord, coord, coord, coord, st.floats(0, 60))
def test_cpa_is_the_minimum_over_the_horizon(px, py, vx, vy, horizon):
    p, v = np.array([px, py]), np.array([vx, vy]) / 10
    d = cpa_distance(p, v, horizon)
    ts = np.linspace(0, horizon, 201)
    sampled = np.linalg.norm(p[None] + v[None] * ts[:, None], axis=1)
    assert d <= np.linalg.norm(p) + 1e-9
    assert d <= sampled.min() + 1e-9 and d >= sampled.min() - 0.01 * (np.linalg.norm(v) * horizon + 1)


@settings(max_examples=50)
@given(st.floats(0, 200, allow_nan=False), st.floats(0, 200, allow_nan=False))
def test_stencil_matches_brute_force_disc(x, y):
    cover = np.zeros((1, *CFG.grid_shape), dtype=bool)
    STENCIL.mark(cover, np.array([[[x, y]]]))
    rows, cols = np.mgrid[0 : CFG.grid_shape[0], 0 : CFG.grid_shape[1]]
    want = ((cols + 0.5) * CFG.cell_m - x) ** 2 + ((rows + 0.5) * CFG.cell_m - y) ** 2 <= CFG.swath_radius**2
    assert np.array_equal(cover[0], want)
