"""Policy bundles and the registry: round trip, versions, and every way a load is refused."""

from __future__ import annotations

import json
import pickle

import pytest
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from services.policy.bundle import BundleError, Registry, bundle_bytes, load_bundle, parse_ref, read_header, save_bundle
from services.policy.decide import Decider, LearnedPolicy
from services.policy.model import AgentConfig, build_agent, frames_to_batch
from tests.policy_frames import DIMS, SPEC, make_frame


def _agent(variant="ggt", seed=0):
    torch.manual_seed(seed)
    return build_agent(variant, AgentConfig(feature_dims=DIMS, feature_spec=SPEC)).eval()


def test_bundle_round_trip_keeps_weights_config_and_cards(tmp_path):
    agent = _agent()
    path = save_bundle(tmp_path / "b.safetensors", agent, "ggt-qmix-complex", 3, provenance={"seed": 1, "steps": 10}, eval_card={"coverage": 0.5})
    b = load_bundle(path, expect_feature_spec=SPEC)
    assert b.ref == "ggt-qmix-complex@3" and b.feature_spec == SPEC
    assert b.header["provenance"] == {"seed": 1, "steps": 10} and b.header["eval_card"] == {"coverage": 0.5}
    assert b.agent.variant == "ggt" and b.agent.cfg == agent.cfg
    batch = frames_to_batch([make_frame(contacts=[(5, 0, 0, 0, 1, 2)])])
    assert torch.equal(agent(batch), b.agent(batch))


@pytest.mark.parametrize("variant", ["transformer", "mlp", "no_tf", "sonar_only"])
def test_every_variant_round_trips(tmp_path, variant):
    agent = _agent(variant)
    b = load_bundle(save_bundle(tmp_path / "b.safetensors", agent, variant, 1))
    batch = frames_to_batch([make_frame(seed=3)])
    assert b.agent.variant == variant and torch.equal(agent(batch), b.agent(batch))


def test_registry_versions_latest_and_manifest(tmp_path):
    reg = Registry(tmp_path)
    assert reg.publish(_agent(seed=0), "ggt-qmix-complex", provenance={"run": "a"}) == "ggt-qmix-complex@1"
    assert reg.publish(_agent(seed=1), "ggt-qmix-complex") == "ggt-qmix-complex@2"
    assert reg.publish(_agent("mlp"), "qmix-complex") == "qmix-complex@1"
    assert reg.resolve("ggt-qmix-complex@latest")[0] == "ggt-qmix-complex@2"
    assert reg.resolve("ggt-qmix-complex")[0] == "ggt-qmix-complex@2"
    assert reg.load("ggt-qmix-complex@1").header["provenance"] == {"run": "a"}
    rows = json.loads((tmp_path / "manifest.json").read_text())["bundles"]
    assert [(r["name"], r["version"]) for r in rows] == [("ggt-qmix-complex", 1), ("ggt-qmix-complex", 2), ("qmix-complex", 1)]
    assert all((tmp_path / r["file"]).is_file() for r in rows)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*(r["file"] for r in rows), "manifest.json"])


def test_registry_refuses_unknown_names_versions_and_bad_references(tmp_path):
    reg = Registry(tmp_path)
    reg.publish(_agent(), "ggt")
    with pytest.raises(BundleError, match="no bundle named"):
        reg.load("nope@1")
    with pytest.raises(BundleError, match="no version 7"):
        reg.load("ggt@7")
    for bad in ("ggt@x", "GGT@1", "../etc@1", ""):
        with pytest.raises(BundleError):
            parse_ref(bad)


def test_registry_refuses_a_file_changed_since_publication(tmp_path):
    reg = Registry(tmp_path)
    reg.publish(_agent(seed=0), "ggt")
    save_bundle(tmp_path / "ggt@1.safetensors", _agent(seed=5), "ggt", 1)  # valid bundle, not the published one
    with pytest.raises(BundleError, match="SHA-256"):
        reg.load("ggt@1")


def test_registry_loads_a_bundle_file_only_when_allowed(tmp_path):
    reg = Registry(tmp_path / "models")
    reg.publish(_agent(), "ggt")
    for path in (save_bundle(tmp_path / "elsewhere.safetensors", _agent(seed=5), "ggt", 9), reg.root / "ggt@1.safetensors"):
        with pytest.raises(BundleError, match="file path.*--allow-bundle-files"):
            reg.load(str(path))
    assert reg.load(str(tmp_path / "elsewhere.safetensors"), allow_files=True).ref == "ggt@9"  # the operator's own choice


def test_registry_refuses_what_its_manifest_does_not_vouch_for(tmp_path):
    reg = Registry(tmp_path)
    reg.publish(_agent(), "ggt")
    manifest = json.loads(reg.manifest_path.read_text())
    for change, match in (({"sha256": None}, "no SHA-256"), ({"file": "../outside@1.safetensors"}, "not a file inside")):
        reg.manifest_path.write_text(json.dumps({**manifest, "bundles": [{**manifest["bundles"][0], **change}]}))
        with pytest.raises(BundleError, match=match):
            reg.load("ggt@1")


@pytest.fixture
def good(tmp_path):
    return save_bundle(tmp_path / "good.safetensors", _agent(), "ggt", 1).read_bytes()


def _refused(tmp_path, data: bytes, match: str, **kw):
    p = tmp_path / "bad.safetensors"
    p.write_bytes(data)
    with pytest.raises(BundleError, match=match):
        load_bundle(p, **kw)


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(BundleError, match="does not exist"):
        load_bundle(tmp_path / "none.safetensors")


@pytest.mark.parametrize("keep", [0, 5, 100, 0.5, 0.999])
def test_truncated_bundle_is_refused(tmp_path, good, keep):
    n = int(len(good) * keep) if isinstance(keep, float) else keep
    _refused(tmp_path, good[:n], "truncated|corrupt|not safetensors")


def test_flipped_weight_byte_is_refused(tmp_path, good):
    bad = bytearray(good)
    bad[-10] ^= 0xFF
    _refused(tmp_path, bytes(bad), "SHA-256")


def test_flipped_header_byte_is_refused(tmp_path, good):
    bad = bytearray(good)
    bad[20] ^= 0x55
    _refused(tmp_path, bytes(bad), "corrupt|JSON|header")


def test_foreign_files_are_refused(tmp_path):
    _refused(tmp_path, b"\x00" * 64, "truncated|corrupt|not safetensors")
    _refused(tmp_path, json.dumps({"weights": [1, 2]}).encode(), "truncated|corrupt|not safetensors")
    _refused(tmp_path, st_save({"w": torch.zeros(3)}), "not a policy bundle")
    _refused(tmp_path, st_save({"w": torch.zeros(3)}, metadata={"usv_fleet_policy": "{not json"}), "not valid JSON")
    header = {"format": "usv-fleet-policy-bundle", "format_version": 99}
    _refused(tmp_path, st_save({"w": torch.zeros(3)}, metadata={"usv_fleet_policy": json.dumps(header)}), "format version 99")


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_pickle_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "pwned"
    _refused(tmp_path, pickle.dumps({"state_dict": _Exploit(marker)}), "truncated|corrupt|not safetensors")
    assert not marker.exists()


def test_weights_that_do_not_fit_the_config_are_refused(tmp_path, good):
    small = _write(tmp_path, "small", bundle_bytes(build_agent("ggt", AgentConfig(feature_dims=DIMS, d_model=64)), "ggt", 1))
    header = read_header(small)  # a d_model 64 config ...
    header["weights_sha256"] = read_header(_write(tmp_path, "good", good))["weights_sha256"]
    forged = st_save(st_load(good), metadata={"usv_fleet_policy": json.dumps(header)})  # ... over d_model 128 weights
    _refused(tmp_path, forged, "do not build")


def _write(tmp_path, name, data):
    p = tmp_path / f"{name}.safetensors"
    p.write_bytes(data)
    return p


def test_feature_spec_mismatch_is_refused(tmp_path, good):
    _refused(tmp_path, good, "feature spec 'spec-test'.*'spec-other'", expect_feature_spec="spec-other")


def test_failed_load_changes_nothing_that_is_running(tmp_path, good):
    reg = Registry(tmp_path / "models")
    ref = reg.publish(_agent(), "ggt")
    decider = Decider(LearnedPolicy(reg.load(ref)))
    before = decider.decide(make_frame(seq=1))
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(good[: len(good) // 2])
    with pytest.raises(BundleError):
        decider.stage(LearnedPolicy(load_bundle(bad)))
    after = decider.decide(make_frame(seq=1))
    assert decider.pending is None and after.bundle == before.bundle == "ggt@1"
    assert after.action == before.action and after.flags == before.flags == 0
