"""A vessel's perception computes only the Self-feature slices its policy reads, and says so in the frame.

The shipped complex bundle reads the state slice alone, so its fleet runs no vision net and no PointNet;
its decisions are the same as on frames that carry every slice, a policy that reads a slice the frames
lack refuses them by name, and a swap to such a policy is refused with the reason.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from protocol import encode
from protocol.keys import Keys
from services.fleet.topology import FleetOptions, fleet_topology, perception_modalities
from services.perception.encoders import (
    FEATURE_MODALITIES,
    check_modalities,
    frame_feature_spec,
    frame_provides,
    load_encoder_bundle,
)
from services.perception.pipeline import PerceptionPipeline
from services.policy.bundle import Registry
from services.policy.decide import Decider, DeciderConfig, failsafe_reason
from services.policy.model import AgentConfig, build_agent
from services.policy.service import PolicyService, PolicyServiceConfig, load_policy
from services.policy.shield import ShieldConfig
from services.sim.config import make_config
from services.sim.core import BatchedSim
from services.transport import client_settings
from tests.policy_frames import DIMS, SPEC, make_frame


def test_the_frame_spec_names_the_slices_computed():
    assert frame_feature_spec("enc-1") == "enc-1"  # every slice: the encoder bundle's id as before
    assert frame_feature_spec("enc-1", ("state", "vision")) == "enc-1;vision,state"  # layout order
    assert frame_provides("enc-1", "enc-1") and frame_provides("enc-1;state", "enc-1", ("state",))
    assert not frame_provides("enc-1;state", "enc-1", ("vision", "sonar", "state"))
    assert not frame_provides("enc-2;state", "enc-1", ("state",))  # other encoders: never
    with pytest.raises(ValueError, match="choose from"):
        check_modalities(["state", "lidar"])
    with pytest.raises(ValueError, match="at least one"):
        check_modalities([])


@pytest.fixture(scope="module")
def frames():
    """Real frames of 2 vessels over 12 steps, through perception computing every slice and state only."""
    cfg = make_config("complex", n_usv=2)
    full_enc = load_encoder_bundle(runtime="onnx")
    state_enc = load_encoder_bundle(runtime="onnx", modalities=("state",))
    sim = BatchedSim(cfg, batch=1, seed=321)
    full = [PerceptionPipeline(i, 2, cfg, full_enc) for i in range(2)]
    lean = [PerceptionPipeline(i, 2, cfg, state_enc) for i in range(2)]
    out = []
    rng = np.random.default_rng(0)
    for k in range(12):
        msgs = sim.sensor_messages_batch(0)
        out += [(full[i].step(sim.time_s, msgs[i], seq=k), lean[i].step(sim.time_s, msgs[i], seq=k)) for i in range(2)]
        sim.step(rng.integers(0, 9, (1, 2)))
    assert "no vision net" in state_enc.runtime_note
    return out, full_enc.spec


def test_state_only_perception_gives_the_same_frame_less_the_slices_not_computed(frames):
    pairs, spec = frames
    v, s = spec.dims["vision"], spec.dims["sonar"]
    for full, lean in pairs:
        assert full.feature_spec == spec.id and lean.feature_spec == f"{spec.id};state"
        np.testing.assert_array_equal(lean.features[v + s :], full.features[v + s :])  # the state slice, bit for bit
        assert not lean.features[: v + s].any() and full.features[:v].any()
        for name in ("kinematics", "mask", "types", "nav", "coverage_crop", "coverage_global", "flags"):
            np.testing.assert_array_equal(getattr(lean, name), getattr(full, name), err_msg=name)


def test_the_shipped_bundle_decides_alike_on_both_and_a_vision_bundle_refuses_the_lean_frames(frames):
    pairs, _ = frames
    shield = DeciderConfig(shield=ShieldConfig.from_scenario(make_config("complex")))
    state_only = load_policy("ggt-qmix-complex@3", Registry(), runtime="onnx")
    assert state_only.modalities == ("state",)
    a, b = Decider(state_only, shield), Decider(state_only, shield)
    for full, lean in pairs:
        x, y = a.decide(full), b.decide(lean)
        assert (x.action, x.flags) == (y.action, y.flags)
        np.testing.assert_array_equal(x.q_values, y.q_values)
    reads_all = load_policy("ggt-qmix-complex@2", Registry(), runtime="onnx")
    full, lean = pairs[0]
    assert failsafe_reason(full, reads_all.feature_spec, reads_all.feature_width, reads_all.modalities) is None
    assert failsafe_reason(lean, reads_all.feature_spec, reads_all.feature_width, reads_all.modalities) == "feature_spec_mismatch"


def test_fleet_up_gives_perception_the_slices_its_bundle_reads():
    assert perception_modalities(FleetOptions(bundle="ggt-qmix-complex@3")) == ("state",)
    assert perception_modalities(FleetOptions(bundle="ggt-qmix-complex@2")) == FEATURE_MODALITIES
    assert perception_modalities(FleetOptions(bundle="baseline:frontier")) == ("state",)
    assert perception_modalities(FleetOptions(bundle="ggt-qmix-complex@3", features="all")) == FEATURE_MODALITIES
    assert perception_modalities(FleetOptions(bundle="ggt-qmix-complex@3", features="sonar, state")) == ("sonar", "state")
    assert perception_modalities(FleetOptions(bundle="no-such-bundle@9")) == FEATURE_MODALITIES  # the policy process reports it
    with pytest.raises(ValueError):
        perception_modalities(FleetOptions(features="radar"))
    specs = [p for p in fleet_topology(FleetOptions(n_usv=2, bundle="ggt-qmix-complex@3")) if p.kind == "perception"]
    assert all(p.args[p.args.index("--modalities") + 1] == "state" for p in specs) and len(specs) == 2


def test_a_swap_to_a_bundle_that_reads_a_missing_slice_is_refused_with_the_reason(tmp_path, zenoh_client, zenoh_router, run_name):
    reg = Registry(tmp_path / "models")
    torch.manual_seed(0)
    reg.publish(build_agent("ggt", AgentConfig(feature_dims=DIMS, feature_spec=SPEC, modalities=("state",))), "lean")
    reg.publish(build_agent("ggt", AgentConfig(feature_dims=DIMS, feature_spec=SPEC)), "full")
    svc = PolicyService(PolicyServiceConfig(usv=0, bundle="lean@1", run=run_name, models=reg.root), client_settings(zenoh_router))
    svc.start()
    try:
        pub = zenoh_client.declare_publisher(Keys(run_name).entities(0))
        time.sleep(0.3)
        pub.put(encode(make_frame(usv=0, seq=0, spec=frame_feature_spec(SPEC, ("state",)))))
        deadline = time.monotonic() + 10
        while svc.counters["decisions"] < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert svc.counters["decisions"] == 1 and svc.counters["failsafe"] == 0  # the lean bundle reads the lean frame
        refused = svc.handle_control({"op": "swap", "to": "full@1"})
        assert not refused["ok"] and "--features all" in refused["error"] and refused["active"] == "lean@1"
        assert svc.handle_control({"op": "swap", "to": "lean@1"})["ok"]
    finally:
        svc.stop()
