"""Tactical Relational Graph: CPA geometry against hand-computed cases, edge types, masks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from protocol.messages import N_KIN, N_TOKENS, TokenType
from services.policy.trg import TRGConfig, attention_mask, build_trg, cpa, padding_adjacency

NO_EDGES = dict(collision_edges=False, proximity_edges=False, cooperative_edges=False)


def frame_kin(own_v=(0.0, 0.0), contacts=(), own_radius=0.0):
    """(1, 16, 7) kinematics and (1, 16) mask in perception's convention: token 0 = Self with ground velocity."""
    kin = np.zeros((1, N_TOKENS, N_KIN), np.float32)
    mask = np.zeros((1, N_TOKENS), bool)
    kin[0, 0] = (0, 0, *own_v, own_radius, TokenType.SELF, 1)
    mask[0, 0] = True
    for i, c in enumerate(contacts, start=1):
        x, y, gvx, gvy = c[:4]
        radius = c[4] if len(c) > 4 else 0.0
        typ = c[5] if len(c) > 5 else TokenType.OBSTACLE_SURFACE
        kin[0, i] = (x, y, gvx - own_v[0], gvy - own_v[1], radius, typ, 1)
        mask[0, i] = True
    return torch.tensor(kin), torch.tensor(mask)


@pytest.mark.parametrize(
    "name, pos, vel, tcpa, dcpa, closing",
    [
        ("head_on", (40, 0), (-4, 0), 10.0, 0.0, True),
        ("crossing_collision", (20, -20), (-2, 2), 10.0, 0.0, True),
        ("crossing_offset", (20, -30), (-2, 2), 12.5, math.sqrt(50), True),
        ("overtaking", (30, 4), (-2, 0), 15.0, 4.0, True),
        ("parallel_lanes_opposite", (50, 10), (-4, 0), 12.5, 10.0, True),
        ("parallel_same_speed", (0, 10), (0, 0), 0.0, 10.0, False),
        ("opening", (10, 0), (2, 0), 0.0, 10.0, False),
        ("opening_diagonal", (-6, -8), (-1, -1), 0.0, 10.0, False),
    ],
)
def test_cpa_matches_hand_computed_cases(name, pos, vel, tcpa, dcpa, closing):
    t, d, c = cpa(torch.tensor([pos], dtype=torch.float32), torch.tensor([vel], dtype=torch.float32), 0.05)
    assert t.item() == pytest.approx(tcpa, abs=1e-4), name
    assert d.item() == pytest.approx(dcpa, abs=1e-4), name
    assert bool(c.item()) is closing, name


def test_cpa_zero_relative_velocity_is_finite_and_not_closing():
    t, d, c = cpa(torch.zeros(1, 2), torch.zeros(1, 2), 0.05)
    assert torch.isfinite(t).all() and torch.isfinite(d).all() and not c.any()


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-50, 50), st.floats(-50, 50), st.floats(-5, 5), st.floats(-5, 5),
)
def test_cpa_distance_is_the_minimum_over_future_times(px, py, vx, vy):
    assume(math.hypot(vx, vy) >= 0.5)  # then the CPA lies within 150 s of now
    p = torch.tensor([[px, py]], dtype=torch.float64)
    v = torch.tensor([[vx, vy]], dtype=torch.float64)
    _, d, _ = cpa(p, v, 0.05)
    ts = torch.linspace(0, 200, 40001, dtype=torch.float64).unsqueeze(-1)
    sampled = torch.linalg.vector_norm(p + v * ts, dim=-1).min()
    assert sampled.item() - 0.04 <= d.item() <= sampled.item() + 1e-6  # grid spacing 5 ms at ≤ ~7 m/s


def test_head_on_contact_gets_a_collision_edge_but_opening_one_does_not():
    cfg = TRGConfig(**{**NO_EDGES, "collision_edges": True})
    kin, mask = frame_kin(own_v=(2, 0), contacts=[(40, 0, -2, 0), (-10, 0, -1, 0)])
    e = build_trg(kin, mask, cfg=cfg)
    assert e.collision[0, 0, 1] and e.collision[0, 1, 0]
    assert not e.collision[0, 0, 2] and not e.collision[0, 2, 0]


def test_collision_edge_respects_horizon_and_safety_distance():
    cfg = TRGConfig(**{**NO_EDGES, "collision_edges": True}, horizon_s=30.0, safety_distance_m=10.0)
    # head-on at 4 m/s closing: tcpa 10 s (in), 40 s (out); offset 9 m (in), 11 m (out)
    kin, mask = frame_kin(own_v=(2, 0), contacts=[(40, 0, -2, 0), (160, 0, -2, 0), (40, 9, -2, 0), (40, 11, -2, 0)])
    e = build_trg(kin, mask, cfg=cfg).collision[0, 0, 1:5].tolist()
    assert e == [True, False, True, False]


def test_collision_distance_is_surface_to_surface():
    cfg = TRGConfig(**{**NO_EDGES, "collision_edges": True}, safety_distance_m=10.0)
    kin, mask = frame_kin(own_v=(2, 0), contacts=[(40, 12, -2, 0, 3.0)], own_radius=2.0)
    assert build_trg(kin, mask, cfg=cfg).collision[0, 0, 1]  # 12 m centres, 7 m surfaces


def test_zero_relative_velocity_pair_has_no_collision_edge_even_when_close():
    cfg = TRGConfig(**{**NO_EDGES, "collision_edges": True})
    kin, mask = frame_kin(own_v=(2, 0), contacts=[(0, 3, 2, 0)])
    assert not build_trg(kin, mask, cfg=cfg).collision.any()


def test_collision_edges_between_two_contacts_use_their_ground_velocities():
    cfg = TRGConfig(**{**NO_EDGES, "collision_edges": True})
    # Self sails north, far from both; contacts 1 and 2 approach each other head-on along y=20
    kin, mask = frame_kin(own_v=(0, 1), contacts=[(-20, 20, 1, 0), (20, 20, -1, 0)])
    e = build_trg(kin, mask, cfg=cfg).collision[0]
    assert e[1, 2] and e[2, 1]


def test_proximity_edges_and_self_loops():
    cfg = TRGConfig(**{**NO_EDGES, "proximity_edges": True}, proximity_radius_m=12.0)
    kin, mask = frame_kin(contacts=[(10, 0, 0, 0), (20, 0, 0, 0)])
    e = build_trg(kin, mask, cfg=cfg)
    assert e.proximity[0, 0, 1] and not e.proximity[0, 0, 2] and e.proximity[0, 1, 2]
    assert e.adjacency[0, 0, 0] and e.adjacency[0, 2, 2]


def test_padded_tokens_have_no_edges_at_all():
    kin, mask = frame_kin(contacts=[(1, 0, 0, 0)])
    kin[0, 5, :2] = 0.5  # a stale token behind the mask, right beside Self
    e = build_trg(kin, mask, cfg=TRGConfig())
    for m in (e.collision, e.proximity, e.cooperative, e.adjacency):
        assert not m[0, 2:].any() and not m[0, :, 2:].any()


def _crop_with_unexplored_east(c=16):
    crop = np.ones((1, c, c), np.float32)
    crop[0, 4:8, 12:16] = 0.0  # region (1, 3): cells rows 4-7 (south of Self), cols 12-15 (east)
    return torch.tensor(crop)


def test_cooperative_edges_join_teammates_heading_to_the_same_unexplored_region():
    cfg = TRGConfig(**{**NO_EDGES, "cooperative_edges": True})
    # region (1, 3) centre: x = (12 + 1.5 - 8) * 5 = 27.5, y = (4 + 1.5 - 8) * 5 = -12.5
    mate_a = (0, 10, 2.0, -1.5, 1.0, TokenType.TEAMMATE)  # from (0, 10) toward (27.5, -12.5)
    mate_b = (0, -10, 2.0, 0.0, 1.0, TokenType.TEAMMATE)  # roughly east from (0, -10)
    mate_c = (0, 5, -2.0, 0.0, 1.0, TokenType.TEAMMATE)  # heading away (west)
    obst = (5, -10, 2.0, 0.0, 1.0, TokenType.OBSTACLE_SURFACE)  # obstacles never have intent
    kin, mask = frame_kin(own_v=(2.0, -0.9), contacts=[mate_a, mate_b, mate_c, obst])
    e = build_trg(kin, mask, _crop_with_unexplored_east(), cfg=cfg).cooperative[0]
    assert e[0, 1] and e[0, 2] and e[1, 2] and e[2, 1]
    assert not e[0, 3] and not e[1, 3] and not e[:, 4].any() and not e.diagonal().any()


def test_no_cooperative_edges_when_the_region_is_covered():
    cfg = TRGConfig(**{**NO_EDGES, "cooperative_edges": True})
    kin, mask = frame_kin(own_v=(2.0, -0.9), contacts=[(0, -10, 2.0, 0.0, 1.0, TokenType.TEAMMATE)])
    assert not build_trg(kin, mask, torch.ones(1, 16, 16), cfg=cfg).cooperative.any()


def test_each_edge_type_switches_off():
    kin, mask = frame_kin(own_v=(2, 0), contacts=[(8, 0, -2, 0, 1.0, TokenType.TEAMMATE)])
    crop = _crop_with_unexplored_east()
    only_self = torch.zeros(1, N_TOKENS, N_TOKENS, dtype=torch.bool)
    only_self[0, 0, 0] = only_self[0, 1, 1] = True
    assert torch.equal(build_trg(kin, mask, crop, cfg=TRGConfig(**NO_EDGES)).adjacency, only_self)
    assert build_trg(kin, mask, crop, cfg=TRGConfig(**{**NO_EDGES, "proximity_edges": True})).adjacency[0, 0, 1]
    assert build_trg(kin, mask, crop, cfg=TRGConfig(**{**NO_EDGES, "collision_edges": True})).adjacency[0, 0, 1]


def test_attention_mask_is_zero_on_edges_minus_inf_elsewhere_and_never_a_full_row():
    kin, mask = frame_kin(contacts=[(5, 0, 0, 0), (29, 0, 0, 0)])
    adj = build_trg(kin, mask, cfg=TRGConfig(**{**NO_EDGES, "proximity_edges": True})).adjacency
    m = attention_mask(adj, mask)
    assert m[0, 0, 0] == 0 and m[0, 0, 1] == 0 and m[0, 0, 2] == float("-inf")
    assert torch.isneginf(m[0, :3, 3:]).all()  # valid rows never see padding
    assert (m == 0).any(-1).all()  # every row, padded ones included, keeps one open entry
    assert set(m.unique().tolist()) == {0.0, float("-inf")}


def test_padding_adjacency_connects_all_valid_tokens_only():
    mask = torch.zeros(1, N_TOKENS, dtype=torch.bool)
    mask[0, :3] = True
    adj = padding_adjacency(mask)
    assert adj[0, :3, :3].all() and not adj[0, 3:].any() and not adj[0, :, 3:].any()


def test_batched_graph_equals_per_frame_graphs():
    rng = np.random.default_rng(0)
    kins, masks, crops = [], [], []
    for _ in range(6):
        contacts = [(*rng.uniform(-30, 30, 2), *rng.uniform(-3, 3, 2), 1.0, rng.choice([1, 2])) for _ in range(rng.integers(0, 9))]
        k, m = frame_kin(own_v=tuple(rng.uniform(-2, 2, 2)), contacts=contacts)
        kins.append(k)
        masks.append(m)
        crops.append(torch.tensor(rng.choice([0.0, 1.0, -1.0], size=(1, 16, 16)).astype(np.float32)))
    big = build_trg(torch.cat(kins), torch.cat(masks), torch.cat(crops))
    for i in range(6):
        one = build_trg(kins[i], masks[i], crops[i])
        assert torch.equal(big.adjacency[i], one.adjacency[0])
