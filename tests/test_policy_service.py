"""Policy service over a real Zenoh router: one action per frame, live swap and rollback, commands."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
import zenoh

from protocol import decode, encode
from protocol.beacon import decode_status
from protocol.keys import Keys
from protocol.messages import Action, ActionFlag, Command, ShoreCommand
from services.policy.bundle import Registry
from services.policy.cli import control
from services.policy.model import AgentConfig, build_agent
from services.policy.service import PolicyService, PolicyServiceConfig
from services.transport import client_settings
from tests.policy_frames import DIMS, SPEC, make_frame

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def registry(tmp_path):
    reg = Registry(tmp_path / "models")
    for seed, name in ((0, "ggt-qmix-complex"), (1, "ggt-qmix-complex"), (2, "other-spec")):
        torch.manual_seed(seed)
        spec = SPEC if name != "other-spec" else "spec-elsewhere"
        reg.publish(build_agent("ggt", AgentConfig(feature_dims=DIMS, feature_spec=spec)), name, provenance={"seed": seed})
    return reg


@pytest.fixture
def service(zenoh_router, run_name, registry):
    svc = PolicyService(PolicyServiceConfig(usv=3, bundle="ggt-qmix-complex@1", run=run_name, models=registry.root), client_settings(zenoh_router))
    svc.start()
    try:
        yield svc
    finally:
        svc.stop()


class ActionLog:
    def __init__(self, session, key):
        self.actions: list[Action] = []
        self._sub = session.declare_subscriber(key, lambda s: self.actions.append(decode(s.payload.to_bytes(), expect=Action)))

    def wait_for(self, n, timeout=10.0):
        end = time.monotonic() + timeout
        while len(self.actions) < n and time.monotonic() < end:
            time.sleep(0.01)
        return self.actions


def _publish_frames(session, key, seqs, period_s, usv=3, **kw):
    pub = session.declare_publisher(key)
    t_next = time.monotonic()
    for seq in seqs:
        pub.put(encode(make_frame(usv=usv, seq=seq, **kw)))
        t_next += period_s
        time.sleep(max(0.0, t_next - time.monotonic()))


def test_live_swap_and_rollback_miss_no_decision(zenoh_client, zenoh_router, run_name, service):
    keys = Keys(run_name)
    log = ActionLog(zenoh_client, keys.action(3))
    time.sleep(0.3)
    n = 150
    pub = threading.Thread(target=_publish_frames, args=(zenoh_client, keys.entities(3), range(n), 0.02))
    pub.start()
    time.sleep(0.8)
    swap = control(zenoh_router, run_name, [3], {"op": "swap", "to": "ggt-qmix-complex@2"}, 5.0)[3]
    assert swap["ok"] and swap["next"] == "ggt-qmix-complex@2"
    time.sleep(0.8)
    back = control(zenoh_router, run_name, [3], {"op": "rollback"}, 5.0)[3]
    assert back["ok"] and back["next"] == "ggt-qmix-complex@1"
    pub.join()
    actions = log.wait_for(n)
    assert sorted(a.seq for a in actions) == list(range(n))  # exactly one action per frame
    actions.sort(key=lambda a: a.seq)
    bundles = [a.bundle for a in actions]
    changes = [i for i in range(1, n) if bundles[i] != bundles[i - 1]]
    assert len(changes) == 2, changes
    i, j = changes
    assert bundles[i - 1] == "ggt-qmix-complex@1" and bundles[i] == "ggt-qmix-complex@2" and bundles[j] == "ggt-qmix-complex@1"
    swapped = [k for k, a in enumerate(actions) if a.flags & ActionFlag.SWAPPED]
    assert swapped == [i, j]
    assert 0 < i < j < n - 1  # both switches happened while frames kept coming
    assert all(a.q_values.shape == (9,) and a.latency_ms > 0 for a in actions)


def test_refused_swap_keeps_the_running_bundle(zenoh_client, zenoh_router, run_name, service, registry):
    bad = registry.root / "ggt-qmix-complex@2.safetensors"
    bad.write_bytes(bad.read_bytes()[:1000])
    for to in ("ggt-qmix-complex@2", "other-spec@1", "nope@4"):
        ans = control(zenoh_router, run_name, [3], {"op": "swap", "to": to}, 5.0)[3]
        assert not ans["ok"] and ans["active"] == "ggt-qmix-complex@1" and ans["pending"] is None, to
    keys = Keys(run_name)
    log = ActionLog(zenoh_client, keys.action(3))
    time.sleep(0.3)
    _publish_frames(zenoh_client, keys.entities(3), range(5), 0.01)
    acts = log.wait_for(5)
    assert len(acts) == 5 and {a.bundle for a in acts} == {"ggt-qmix-complex@1"} and not any(a.flags & ActionFlag.SWAPPED for a in acts)


def test_swap_requests_cannot_name_a_file(zenoh_router, run_name, service, registry, tmp_path):
    from services.policy.bundle import save_bundle

    outside = save_bundle(tmp_path / "x.safetensors", build_agent("ggt", AgentConfig(feature_dims=DIMS, feature_spec=SPEC)), "ggt-qmix-complex", 99)
    for to in (str(outside), str(registry.root / "ggt-qmix-complex@2.safetensors")):
        ans = control(zenoh_router, run_name, [3], {"op": "swap", "to": to}, 5.0)[3]
        assert not ans["ok"] and "--allow-bundle-files" in ans["error"] and ans["pending"] is None, to
    assert service.counters["swaps_refused"] == 2 and service.counters["swap_requests"] == 0
    assert control(zenoh_router, run_name, [3], {"op": "swap", "to": "ggt-qmix-complex@2"}, 5.0)[3]["ok"]  # the registry's is fine


def test_an_operator_flag_lets_the_policy_load_bundle_files(zenoh_router, run_name, registry, tmp_path):
    from services.policy.bundle import save_bundle

    outside = save_bundle(tmp_path / "x.safetensors", build_agent("ggt", AgentConfig(feature_dims=DIMS, feature_spec=SPEC)), "ggt-qmix-complex", 99)
    cfg = PolicyServiceConfig(usv=0, bundle=str(outside), run=run_name, models=registry.root, allow_bundle_files=True)
    svc = PolicyService(cfg, client_settings(zenoh_router))
    assert svc.decider.policy.name == "ggt-qmix-complex@99"
    assert svc.handle_control({"op": "swap", "to": str(registry.root / "ggt-qmix-complex@1.safetensors")})["ok"]
    proc = subprocess.run([sys.executable, "-m", "services.policy", "--usv", "0", "--bundle", str(outside), "--models", str(registry.root)],
                          cwd=REPO, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2 and "--allow-bundle-files" in proc.stderr  # off unless the operator says so


def test_shore_commands_and_failsafe_over_zenoh(zenoh_client, run_name, service):
    keys = Keys(run_name)
    log = ActionLog(zenoh_client, keys.action(3))
    cmd = zenoh_client.declare_publisher(keys.shore_command(3))
    time.sleep(0.3)
    _publish_frames(zenoh_client, keys.entities(3), [0], 0.0)
    cmd.put(encode(ShoreCommand(usv=3, seq=1, stamp_s=0.0, command=int(Command.HOLD))))
    time.sleep(0.2)
    _publish_frames(zenoh_client, keys.entities(3), [1], 0.0)
    _publish_frames(zenoh_client, keys.entities(3), [2], 0.0, spec="a-different-spec")
    acts = log.wait_for(3)
    assert [a.seq for a in acts] == [0, 1, 2]
    assert acts[1].flags == ActionFlag.HOLD_COMMANDED and acts[1].action == 0
    assert acts[2].flags == ActionFlag.FAILSAFE and service.counters["failsafe_feature_spec_mismatch"] == 1


def test_frames_of_other_vessels_get_no_action_and_status_frames_flow(zenoh_client, run_name, service):
    keys = Keys(run_name)
    log = ActionLog(zenoh_client, keys.all_actions())
    statuses = []
    zenoh_client.declare_subscriber(keys.status(3), lambda s: statuses.append(decode_status(s.payload.to_bytes())))
    time.sleep(0.3)
    _publish_frames(zenoh_client, keys.entities(4), [0, 1], 0.0, usv=4)  # vessel 4's key: policy 3 must not listen
    _publish_frames(zenoh_client, keys.entities(3), [0], 0.0, usv=5)  # wrong vessel id on 3's key: dropped
    _publish_frames(zenoh_client, keys.entities(3), [1], 0.0)
    acts = log.wait_for(1)
    time.sleep(0.3)
    assert [(a.usv, a.seq) for a in acts] == [(3, 1)] and service.counters["foreign_frames"] == 1
    assert statuses and statuses[0].bundle.startswith("ggt-qmix-complex")


def test_policy_process_starts_answers_and_exits_cleanly_on_sigterm(zenoh_client, zenoh_router, run_name, registry):
    keys = Keys(run_name)
    liveliness = []
    zenoh_client.liveliness().declare_subscriber(keys.alive("policy", 1), lambda s: liveliness.append(s.kind))
    log = ActionLog(zenoh_client, keys.action(1))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "services.policy", "--usv", "1", "--bundle", "ggt-qmix-complex@latest", "--models", str(registry.root),
           "--router", zenoh_router, "--run", run_name]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        end = time.monotonic() + 60
        while not liveliness and time.monotonic() < end:
            time.sleep(0.05)
        assert liveliness == [zenoh.SampleKind.PUT]
        _publish_frames(zenoh_client, keys.entities(1), [0, 1, 2], 0.02, usv=1)
        acts = log.wait_for(3)
        assert [a.bundle for a in acts] == ["ggt-qmix-complex@2"] * 3
        status = control(zenoh_router, run_name, [1], {"op": "status"}, 5.0)[1]
        assert status["active"] == "ggt-qmix-complex@2" and status["counters"]["decisions"] == 3
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
        time.sleep(0.3)
        assert liveliness[-1] == zenoh.SampleKind.DELETE
    finally:
        if proc.poll() is None:
            proc.kill()
        out = proc.stdout.read().decode()
    assert "stopped" in out, out


def test_policy_process_refuses_to_start_on_a_bad_bundle(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "services.policy", "--usv", "0", "--bundle", "nope@1", "--models", str(tmp_path)],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "no bundle named 'nope'" in proc.stderr


def test_cli_swap_all_reports_each_vessel(zenoh_router, run_name, registry, capsys):
    from services.fleet.cli import main

    services = [PolicyService(PolicyServiceConfig(usv=i, bundle="ggt-qmix-complex@1", run=run_name, models=registry.root), client_settings(zenoh_router)) for i in range(2)]
    for s in services:
        s.start()
    try:
        rc = main(["policy", "--models", str(registry.root), "swap", "--all", "--n-usv", "3", "--to", "ggt-qmix-complex@2", "--router", zenoh_router, "--run", run_name, "--timeout", "2"])
        out = capsys.readouterr().out
        assert rc == 1  # vessel 2 has no policy process
        assert "usv 0: active ggt-qmix-complex@1 -> ggt-qmix-complex@2" in out and "usv 2: no answer" in out
        assert all(s.decider.pending.name == "ggt-qmix-complex@2" for s in services)
        assert main(["policy", "--models", str(registry.root), "list"]) == 0
        listing = capsys.readouterr().out
        assert "ggt-qmix-complex@1" in listing and "other-spec@1" in listing
        assert main(["policy", "--models", str(registry.root), "show", "ggt-qmix-complex@latest"]) == 0
        assert json.loads(capsys.readouterr().out)["provenance"] == {"seed": 1}
    finally:
        for s in services:
            s.stop()


def test_baseline_runs_through_the_same_interface_and_swaps_with_a_bundle(zenoh_client, zenoh_router, run_name, registry):
    from services.sim.config import make_config

    cfg = PolicyServiceConfig(usv=0, bundle="baseline:boustrophedon", run=run_name, models=registry.root, scenario=make_config("simple"))
    svc = PolicyService(cfg, client_settings(zenoh_router))
    svc.start()
    try:
        keys = Keys(run_name)
        log = ActionLog(zenoh_client, keys.action(0))
        time.sleep(0.3)
        _publish_frames(zenoh_client, keys.entities(0), [0], 0.0, usv=0, spec="whatever-perception-has")
        assert log.wait_for(1)[0].bundle == "baseline:boustrophedon"
        assert svc.handle_control({"op": "swap", "to": "ggt-qmix-complex@1"})["ok"]
        _publish_frames(zenoh_client, keys.entities(0), [1], 0.0, usv=0)
        acts = log.wait_for(2)
        assert acts[1].bundle == "ggt-qmix-complex@1" and acts[1].flags & ActionFlag.SWAPPED
        assert not svc.handle_control({"op": "swap", "to": "baseline:nonesuch"})["ok"]
    finally:
        svc.stop()
