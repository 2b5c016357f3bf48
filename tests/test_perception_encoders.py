"""Encoder bundle: feature-spec id stability, round trip, refusal of a corrupt bundle, batch = single."""

import numpy as np
import pytest
import torch

from services.perception.encoders import (
    EncoderBundleError,
    EncoderConfig,
    Encoders,
    fuse_resnet,
    load_encoder_bundle,
    make_bundle,
    parameter_counts,
    random_bundle,
    save_encoder_bundle,
)

SMALL = EncoderConfig(resnet_width=8, vision_dim=16, sonar_dim=8, state_dim=8, pointnet_widths=(16, 32), state_hidden=16)


def inputs(b=2, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 255, (b, 64, 64, 3), dtype=np.uint8), rng.normal(0, 20, (b, 1024, 3)).astype(np.float32), rng.normal(0, 1, (b, 12)).astype(np.float32)


def test_feature_spec_id_is_stable_and_depends_on_weights_and_config():
    a, b = random_bundle(0, SMALL), random_bundle(0, SMALL)
    assert a.spec.id == b.spec.id and a.spec.id.startswith("enc-")
    assert random_bundle(1, SMALL).spec.id != a.spec.id
    torch.manual_seed(0)
    other_cfg = make_bundle(Encoders(EncoderConfig(**{**SMALL.__dict__, "sonar_scale_m": 30.0})))
    assert other_cfg.spec.id != a.spec.id
    assert a.spec.dims == {"vision": 16, "sonar": 8, "state": 8} and a.spec.total == 32


def test_bundle_round_trips_through_a_file(tmp_path):
    b = random_bundle(3, SMALL)
    b.card["note"] = "x"
    path = save_encoder_bundle(b, tmp_path / "enc.safetensors")
    back = load_encoder_bundle(path)
    assert back.spec == b.spec and back.card["note"] == "x"
    x = inputs()
    assert np.allclose(back.encode(*x), b.encode(*x), atol=1e-5)


def test_corrupt_bundle_is_refused(tmp_path):
    path = save_encoder_bundle(random_bundle(0, SMALL), tmp_path / "enc.safetensors")
    raw = bytearray(path.read_bytes())
    raw[-100] ^= 0xFF  # flip a weight byte
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(bytes(raw))
    with pytest.raises(EncoderBundleError, match="hashes to"):
        load_encoder_bundle(bad)
    trunc = tmp_path / "trunc.safetensors"
    trunc.write_bytes(bytes(raw[: len(raw) // 2]))
    with pytest.raises(EncoderBundleError, match="unreadable"):
        load_encoder_bundle(trunc)
    with pytest.raises(EncoderBundleError, match="pretrain"):
        load_encoder_bundle(tmp_path / "none.safetensors")


def test_batched_encoding_equals_one_at_a_time():
    b = random_bundle(0, SMALL)
    img, pts, st = inputs(4)
    batch = b.encode(img, pts, st)
    single = np.concatenate([b.encode(img[i : i + 1], pts[i : i + 1], st[i : i + 1]) for i in range(4)])
    assert batch.shape == (4, 32) and np.allclose(batch, single, atol=1e-5)


def test_fused_resnet_matches_the_trained_one():
    torch.manual_seed(0)
    enc = Encoders(SMALL)
    enc.train()
    enc.vision(torch.randn(8, 3, 64, 64))  # move the BatchNorm statistics off their defaults
    enc.eval()
    x = torch.randn(2, 3, 64, 64)
    with torch.inference_mode():
        assert torch.allclose(fuse_resnet(enc.vision)(x.contiguous(memory_format=torch.channels_last)), enc.vision(x), atol=1e-4)


def test_default_resnet_is_resnet18_shaped():
    counts = parameter_counts(Encoders(EncoderConfig(resnet_width=64)))
    assert 11_000_000 < counts["vision"] < 11_400_000  # ResNet-18 trunk is 11.2 M
