"""`./fleet explain`: a recorded decision re-run through the deployed path, taken apart and drawn.

The fast tests record a few steps of the real complex sim through the real perception pipeline
(shipped encoders) and the real Decider (shipped bundle, shield) with the fleet's own recorder,
exactly as `./fleet up --record` lays the channels out; the slow one records a real `fleet up`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import pytest

from protocol import encode
from protocol.keys import Keys
from protocol.messages import Action, ActionFlag, Command
from services.policy import explain
from services.policy.bundle import Registry
from services.policy.decide import BaselinePolicy, Decider, DeciderConfig, LearnedPolicy
from services.policy.shield import ShieldConfig
from services.sim.recording import McapRecorder
from services.transport import process_zid

BUNDLE = "ggt-qmix-complex@2"
N_USV, STEPS = 2, 6
SHORE_COMMANDS = {1: Command.HOLD, 3: Command.RESUME, 4: Command.RETURN_TO_START}
"""What the shore told usv 0 before its decision at these steps (the `commanded` recording)."""
FAST = explain.ExplainConfig(dpi=50)


def _args(recording, usv=0, step=None, steps=None, episode=0, out=None, scenario=None, overrides=()):
    return argparse.Namespace(
        recording=recording, usv=usv, step=step, steps=steps, episode=episode, out=out, models=None, scenario=scenario, overrides=list(overrides)
    )


def _write(path, steps, tamper=None):
    """A fleet recording of `steps`: [(frames, actions, truth, t)], laid out as the sim's recorder does; `tamper(action)` edits actions."""
    keys, rec = Keys("texplain"), McapRecorder(path)
    zids = {f"{kind}-{i}": process_zid(f"{kind}-{i}") for kind in ("perception", "policy") for i in range(N_USV)}
    try:
        for frames, actions, truth, t in steps:
            rec.write_sample(keys.truth(), encode(truth), t, source="sim", zid=process_zid("sim"))
            for f, a in zip(frames, actions):
                rec.write_sample(keys.entities(f.usv), encode(f), t, source=f"perception-{f.usv}", zid=zids[f"perception-{f.usv}"])
                a = tamper(a) if tamper is not None else a
                rec.write_sample(keys.action(a.usv), encode(a), t, source=f"policy-{a.usv}", zid=zids[f"policy-{a.usv}"])
    finally:
        rec.close()
    return path


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Real sim + perception + Decider for STEPS steps; one recording of the GGT bundle acting, one of frontier deciding on the same frames."""
    from services.perception.pipeline import PerceptionPipeline
    from services.policy.baselines import make_policy
    from services.sim.config import make_config
    from services.sim.core import BatchedSim

    cfg = make_config("complex", n_usv=N_USV)
    sim = BatchedSim(cfg, batch=1, seed=11)
    pipes = [PerceptionPipeline(i, N_USV, cfg) for i in range(N_USV)]
    shield = DeciderConfig(shield=ShieldConfig.from_scenario(cfg))
    bundle = Registry().load(BUNDLE)
    ggt, commanded = Decider(LearnedPolicy(bundle), shield), Decider(LearnedPolicy(bundle), shield)
    frontier = Decider(BaselinePolicy("frontier", make_policy("frontier", cfg)), shield)
    ggt_steps, frontier_steps, commanded_steps = [], [], []
    for k in range(STEPS):
        frames = [p.step(sim.time_s, sim.sensor_messages(0, i), seq=k) for i, p in enumerate(pipes)]
        if k in SHORE_COMMANDS:
            commanded.command(SHORE_COMMANDS[k], usv=0)
        acts = [ggt.decide(f) for f in frames]
        truth = sim.truth(0)
        ggt_steps.append((frames, acts, truth, sim.time_s))
        frontier_steps.append((frames, [frontier.decide(f) for f in frames], truth, sim.time_s))
        commanded_steps.append((frames, [commanded.decide(f) for f in frames], truth, sim.time_s))
        sim.step(np.array([[a.action for a in acts]]))
    tmp = tmp_path_factory.mktemp("explain")
    return {
        "ggt": _write(tmp / "ggt.mcap", ggt_steps),
        "frontier": _write(tmp / "frontier.mcap", frontier_steps),
        "commanded": _write(tmp / "commanded.mcap", commanded_steps),
        "steps": ggt_steps,
        "tmp": tmp,
    }


@pytest.fixture(scope="module")
def explained(recorded):
    out = recorded["tmp"] / "out-ggt"
    code = explain.run(_args(recorded["ggt"], usv=1, steps="3-4", out=out), FAST)
    return code, out


def test_explain_renders_the_pictures_and_the_recomputed_action_is_the_recorded_one(explained, recorded):
    code, out = explained
    assert code == 0
    for step in (3, 4):
        stem = f"ep0-step{step:03d}"
        for part in ("map", "attention", "q"):
            png = out / f"{stem}-{part}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5_000, png
        data = json.loads((out / f"{stem}.json").read_text())
        recorded_action = recorded["steps"][step][1][1]
        assert data["match"] and data["mismatches"] == []
        assert data["chosen"]["recorded"] == data["chosen"]["recomputed"]
        assert data["q_values"] == pytest.approx(list(recorded_action.q_values), abs=1e-6)
        assert data["attention"]["applicable"] and data["attention"]["layers"] == 4 and data["trg_gates_attention"]
        assert data["tokens"][0]["label"] == "S0"
        for edge in data["edges"]:
            assert set(edge["types"]) <= {"collision", "proximity", "cooperative"} and edge["tcpa_s"] is not None
    table = (out / "explain.md").read_text()
    assert "| ep | step | bundle |" in table and "ep0-step003-map.png" in table


def test_masked_pairs_have_zero_attention_in_the_pictures_data(explained):
    _, out = explained
    for step in (3, 4):
        z = np.load(out / f"ep0-step{step:03d}.npz")
        att, allowed, valid = z["attention_LHTT"], z["allowed_TT"], z["valid_T"]
        assert att.shape == (4, 4, 16, 16)
        pad_loop = np.eye(16, dtype=bool) & ~valid[:, None]
        assert np.array_equal(allowed, z["adjacency_TT"] | pad_loop), "the agent's mask is the TRG's adjacency"
        assert (~allowed).any()
        assert (att[..., ~allowed] == 0).all(), "a masked (non-edge) pair got attention"
        assert (att[..., allowed] > 0).all()
        assert np.allclose(att.sum(-1), 1.0, atol=1e-5)
        edges = z["collision_TT"] | z["proximity_TT"] | z["cooperative_TT"]
        assert np.array_equal(z["adjacency_TT"], edges | (np.eye(16, dtype=bool) & valid[:, None]))


def test_a_recorded_action_the_bundle_would_not_take_is_reported_as_a_mismatch(recorded, capsys):
    def flip(a: Action) -> Action:
        if a.usv == 0 and a.seq == 2:
            a = dataclasses.replace(a, action=(a.action + 4) % 9)
        return a

    path = _write(recorded["tmp"] / "tampered.mcap", recorded["steps"], tamper=flip)
    code = explain.run(_args(path, usv=0, step=2, out=recorded["tmp"] / "out-tampered"), FAST)
    assert code == 3
    err = capsys.readouterr().err
    assert "MISMATCH usv 0 episode 0 step 2: action: recorded" in err
    data = json.loads((recorded["tmp"] / "out-tampered" / "ep0-step002.json").read_text())
    assert not data["match"] and data["chosen"]["recorded"] != data["chosen"]["recomputed"]


def test_a_bundle_the_registry_lacks_is_a_clear_error(recorded, capsys):
    def rename(a: Action) -> Action:
        return dataclasses.replace(a, bundle="ggt-qmix-complex@99")

    path = _write(recorded["tmp"] / "unknown-bundle.mcap", recorded["steps"], tamper=rename)
    assert explain.run(_args(path, usv=0, step=1, out=recorded["tmp"] / "out-unknown"), FAST) == 2
    assert "ran 'ggt-qmix-complex@99'" in capsys.readouterr().err
    assert not (recorded["tmp"] / "out-unknown").exists()


def test_a_baseline_has_no_attention_but_its_tokens_edges_shield_and_action_are_drawn(recorded):
    out = recorded["tmp"] / "out-frontier"
    assert explain.run(_args(recorded["frontier"], usv=0, step=STEPS - 1, out=out), FAST) == 0
    stem = f"ep0-step{STEPS - 1:03d}"
    data = json.loads((out / f"{stem}.json").read_text())
    assert data["bundle"] == "baseline:frontier" and data["match"]
    assert not data["attention"]["applicable"] and "not applicable" in data["attention"]["note"]
    assert data["score_kind"] == "planner" and len(data["shield"]["contact_margin_m"]) == 9
    assert all((out / f"{stem}-{p}.png").stat().st_size > 2_000 for p in ("map", "attention", "q"))
    assert np.load(out / f"{stem}.npz")["attention_LHTT"].size == 0


def test_every_recorded_decision_of_the_planner_replays_exactly(recorded):
    """The frontier planner keeps a belief: each decision matches only because every earlier frame was replayed."""
    log = explain.read_vessel(recorded["frontier"], 1)
    scenario = explain.scenario_for(log, None, {})
    assert scenario.name == "complex" and scenario.n_usv == N_USV, "the scenario and fleet size come from the recording"
    got = explain.explain_vessel(log, [(0, k) for k in range(STEPS)], scenario)
    assert [e.frame.seq for e in got] == list(range(STEPS))
    assert all(e.matched for e in got), [e.mismatches for e in got]


def test_shore_hold_and_return_are_replayed_from_the_recorded_flags(recorded):
    """HOLD, RESUME, then RETURN_TO_START: steering home matches only with the first fix of step 0 replayed."""
    log = explain.read_vessel(recorded["commanded"], 0)
    got = explain.explain_vessel(log, [(0, k) for k in range(STEPS)], explain.scenario_for(log, None, {}))
    assert all(e.matched for e in got), [e.mismatches for e in got]
    flags = [e.recomputed.flags for e in got]
    assert flags[1] == flags[2] == ActionFlag.HOLD_COMMANDED and flags[3] == 0 and flags[4] == flags[5] == ActionFlag.RETURNING
    out = recorded["tmp"] / "out-commanded"
    assert explain.run(_args(recorded["commanded"], usv=0, step=STEPS - 1, out=out), FAST) == 0
    home = json.loads((out / f"ep0-step{STEPS - 1:03d}.json").read_text())
    assert home["match"] and home["score_kind"] == "return" and home["chosen"]["recomputed"] != "hold"
    assert not home["attention"]["applicable"] and "did not run" in home["attention"]["note"]


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"recording": "missing.mcap"}, "does not exist"),
        ({"usv": 5}, "no entity frames of usv 5"),
        ({"step": 50}, "no entity frame for steps 50-50"),
        ({"steps": "7-3"}, "ends before it starts"),
        ({"steps": "three"}, "K1-K2"),
        ({"episode": 2}, "has episodes [0]"),
        ({"scenario": "simple"}, "harbour is 300 m × 300 m"),
    ],
)
def test_bad_input_is_refused_with_what_to_do_and_writes_nothing(recorded, capsys, kw, message):
    out = recorded["tmp"] / "out-refused"
    kw = {"step": 1, **kw} if "steps" not in kw else kw
    if "recording" in kw:
        kw["recording"] = recorded["tmp"] / kw["recording"]
    args = _args(**{"recording": recorded["ggt"], "out": out, **kw})
    assert explain.run(args, FAST) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_explain_a_recorded_complex_fleet_run(tmp_path, run_name):
    """`fleet up` in the complex harbour with the shipped GGT bundle: every decision of both vessels replays exactly; pictures for three."""
    from tests.e2e import FleetRun

    rec = tmp_path / "run.mcap"
    fleet = FleetRun(
        args=["--mode", "lockstep", "--episodes", "1", "--scenario", "complex", "--n-usv", "2", "--set", "episode_steps=20",
              "--bundle", BUNDLE, "--record", str(rec), "--no-shore"],  # fmt: skip
        tmp=tmp_path, run=run_name,
    )
    fleet.start()
    assert fleet.wait(240) == 0, fleet.output[-3000:]
    for usv in range(2):
        log = explain.read_vessel(rec, usv)
        assert (log.scenario, log.n_usv, log.grid_shape) == ("complex", 2, (60, 60))
        steps = [(0, int(d.frame.seq)) for d in log.decisions]
        assert len(steps) >= 20 and all(d.action is not None for d in log.decisions)
        got = explain.explain_vessel(log, steps, explain.scenario_for(log, None, {}))
        assert all(e.matched for e in got), [(e.frame.seq, e.mismatches) for e in got if not e.matched]
        assert all(e.attention_LHTT is not None for e in got if e.score_kind == "q")
    out = tmp_path / "out"
    assert explain.run(_args(rec, usv=1, steps="6-8", out=out), FAST) == 0
    for step in (6, 7, 8):
        z = np.load(out / f"ep0-step{step:03d}.npz")
        assert (z["attention_LHTT"][..., ~z["allowed_TT"]] == 0).all()
        assert all((out / f"ep0-step{step:03d}-{p}.png").exists() for p in ("map", "attention", "q"))


@pytest.mark.parametrize("option", [{"advice": "frontier"}, {"last_action": True}], ids=["advice", "last_action"])
def test_a_bundle_that_reads_an_action_input_replays_exactly(recorded, option):
    """A bundle reading the planner's advice or its last action: explain feeds the network what the vessel's Decider
    fed it (the planner re-run over the vessel's frames in order, the action applied before), so every recomputed
    decision, Q-values included, is the recorded one."""
    import torch

    from services.policy.model import build_agent
    from services.sim.config import make_config

    shipped = Registry().load(BUNDLE)
    torch.manual_seed(3)
    agent = build_agent(shipped.header["variant"], dataclasses.replace(shipped.agent.cfg, **option))
    reg = Registry(recorded["tmp"] / f"models-{next(iter(option))}")
    ref = reg.publish(agent, "ggt-qmix-complex")
    decider = Decider(LearnedPolicy(reg.load(ref), make_config("complex", n_usv=N_USV)), DeciderConfig(shield=ShieldConfig.from_scenario(make_config("complex", n_usv=N_USV))))
    steps = [(frames, [decider.decide(f) for f in frames], truth, t) for frames, _, truth, t in recorded["steps"]]
    assert len({a.action for _, acts, _, _ in steps for a in acts}) > 1
    path = _write(recorded["tmp"] / f"input-{next(iter(option))}.mcap", steps)
    args = _args(path, usv=1, steps=f"{STEPS - 2}-{STEPS - 1}", out=recorded["tmp"] / f"out-input-{next(iter(option))}")
    args.models = reg.root
    assert explain.run(args, FAST) == 0
    data = json.loads((args.out / f"ep0-step{STEPS - 1:03d}.json").read_text())
    assert data["match"] and data["q_values"] == pytest.approx(list(steps[-1][1][1].q_values), abs=1e-6)
