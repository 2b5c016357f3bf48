"""Scenario configs: the named scenarios, overrides from code and from `--set k=v`."""

from __future__ import annotations

import pytest

from services.sim.config import SCENARIOS, ScenarioConfig, make_config, parse_overrides


def test_scenarios_follow_design_table():
    s, c = make_config("simple"), make_config("complex")
    assert (s.map_w, s.n_usv, s.n_obstacles, s.current_speed, s.gps_sigma, s.episode_steps) == (200, 4, 15, 0, 1.0, 300)
    assert (c.map_w, c.n_usv, c.n_obstacles, c.gps_sigma, c.episode_steps) == (300, 8, 50, 2.5, 400)
    assert c.current_speed - c.vortex_speed >= 0.3 and c.current_speed + c.vortex_speed <= 0.8
    assert c.sonar_miss_prob == 0.1 and c.sonar_ghost_prob == 0.05 and c.obstacle_drift_max == 0.15
    assert c.submerged_motion == "moored" and c.surface_current_factor == 1.0
    assert s.swath_radius == c.swath_radius == 7.5 and s.cell_m == 5 and s.dt == 2


def test_make_config_applies_overrides():
    cfg = make_config("complex", current_speed=0.8, n_usv=4)
    assert cfg.current_speed == 0.8 and cfg.n_usv == 4 and cfg.map_w == 300
    assert SCENARIOS["complex"].current_speed == 0.55  # the registry is untouched


def test_unknown_override_lists_valid_names():
    with pytest.raises(ValueError, match="unknown scenario parameter.*current_speed"):
        make_config("complex", curent_speed=0.8)
    with pytest.raises(ValueError, match="unknown scenario 'harbour'"):
        make_config("harbour")


def test_parse_overrides_types_by_field():
    out = parse_overrides(["current_speed=0.8", "n_usv=4", "name=x"])
    assert out == {"current_speed": 0.8, "n_usv": 4, "name": "x"}
    assert type(out["n_usv"]) is int and type(out["current_speed"]) is float


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("n_usv=four", "expected a int"),
        ("current_speed", "must look like name=value"),
        ("warp=9", "valid ones are: name, map_w"),
    ],
)
def test_parse_overrides_rejects_bad_items(item, message):
    with pytest.raises(ValueError, match=message):
        parse_overrides([item])


def test_inconsistent_config_is_refused():
    with pytest.raises(ValueError, match="cruise_speed"):
        ScenarioConfig(cruise_speed=5.0)
