"""`./fleet sim`: metrics table, JSON and PNG from a short batch of episodes."""

from __future__ import annotations

import argparse
import json

from services.policy import sim_cli as cli


def _args(tmp_path, *extra: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    return p.parse_args(["--scenario", "simple", "--episodes", "2", "--set", "episode_steps=25", "--out", str(tmp_path), *extra])


def test_fleet_sim_writes_metrics_json_and_png(tmp_path, capsys):
    assert cli.run(_args(tmp_path, "--policy", "frontier", "--seed", "3")) == 0
    out = capsys.readouterr().out
    assert "coverage_rate" in out and "± std" in out
    record = json.loads((tmp_path / "simple-frontier-s3.json").read_text())
    assert record["steps"] == 25 and len(record["episodes"]) == 2 and record["overrides"] == {"episode_steps": 25}
    five = {"coverage_rate", "collisions", "synergy", "path_efficiency", "energy"}
    milestone = {"reached_90", "time_to_90_s", "synergy_to_90", "path_efficiency_to_90"}
    assert five | {"reached_90"} <= set(record["summary"]) <= five | milestone  # the time and κ to 90 % only once reached
    assert record["summary"]["coverage_rate"]["mean"] > 0.05
    assert (tmp_path / "simple-frontier-s3.png").stat().st_size > 10_000


def test_fleet_sim_refuses_an_unknown_override(tmp_path, capsys):
    assert cli.run(_args(tmp_path, "--set", "warp_speed=9")) == 2
    assert "warp_speed" in capsys.readouterr().out
