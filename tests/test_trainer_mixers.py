"""Mixer contract and QMIX monotonicity (∂Q_tot/∂Q_i ≥ 0)."""

from __future__ import annotations

import pytest
import torch

from services.mixer_trainer.mixers import QMixer, VDNMixer, build_mixer


@pytest.mark.parametrize("name", ["qmix", "vdn"])
def test_mixer_maps_batch_of_agent_q_to_one_value(name):
    mixer = build_mixer(name, n_agents=4, state_dim=10)
    out = mixer(torch.randn(7, 4), torch.randn(7, 10))
    assert out.shape == (7, 1)


@pytest.mark.parametrize("cls", [QMixer, VDNMixer])
def test_mixer_rejects_wrong_shapes_on_entry(cls):
    mixer = cls(4, 10)
    with pytest.raises(ValueError, match=r"\(B, 4\)"):
        mixer(torch.randn(7, 4, 1), torch.randn(7, 10))
    with pytest.raises(ValueError, match="global state"):
        mixer(torch.randn(7, 4), torch.randn(6, 10))


def test_iql_has_no_mixer_and_unknown_name_lists_choices():
    assert build_mixer("iql", 4, 10) is None
    with pytest.raises(ValueError, match="qmix, vdn, iql"):
        build_mixer("qtran", 4, 10)


def test_qmix_is_monotonic_in_every_agent_q():
    torch.manual_seed(0)
    for _ in range(5):
        mixer = QMixer(n_agents=8, state_dim=24)
        for p in mixer.parameters():  # spread the weights so negative hypernet outputs occur
            torch.nn.init.normal_(p, std=1.0)
        q = (torch.randn(256, 8) * 5).requires_grad_()
        state = torch.randn(256, 24) * 3
        (grad,) = torch.autograd.grad(mixer(q, state).sum(), q)
        assert (grad >= 0).all()
        assert (grad > 0).any()


def test_qmix_bias_and_value_depend_on_state():
    torch.manual_seed(1)
    mixer = QMixer(n_agents=3, state_dim=5)
    q = torch.zeros(2, 3)
    s = torch.randn(2, 5)
    out = mixer(q, s)
    assert not torch.allclose(out[0], out[1])


def test_vdn_is_the_sum():
    q = torch.tensor([[1.0, 2.0, -0.5]])
    assert VDNMixer(3, 2)(q, torch.zeros(1, 2)).item() == pytest.approx(2.5)
