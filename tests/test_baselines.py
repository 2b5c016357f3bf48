"""Classical baselines: coverage in the simple scenario, and one core behind both entry points."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.actions import ACTION_DIRS
from protocol.messages import N_KIN, N_TOKENS, EntityFrame, TokenType
from services.policy.baselines import Boustrophedon, Frontier, avoid, block_regions, make_policy, route_field
from services.sim.config import make_config
from services.sim.core import BatchedSim


def _coverage(policy: str, steps: int, seed: int = 0) -> tuple[float, float]:
    cfg = make_config("simple")
    sim = BatchedSim(cfg, batch=2, seed=seed, sensors=("nav", "radar", "sonar"))
    pol = make_policy(policy, cfg, batch=2)
    for _ in range(steps):
        sim.step(pol.act_sim(sim))
    m = [sim.episode_metrics(b) for b in range(2)]
    return float(np.mean([x["coverage_rate"] for x in m])), float(np.mean([x["collisions"] for x in m]))


@pytest.mark.parametrize("policy", ["boustrophedon", "frontier"])
def test_planners_cover_the_simple_harbour(policy):
    cov, _ = _coverage(policy, 150)
    rnd, _ = _coverage("random", 150)
    assert cov > 0.45 and cov > 2 * rnd


def test_avoidance_turns_off_a_blocked_heading():
    cfg = make_config("simple")
    nav = np.array([[100.0, 100.0, 0.0, 2.5, 2.5, 0.0, 1.0]])
    kin = np.zeros((1, 15, N_KIN))
    mask = np.zeros((1, 15), dtype=bool)
    assert avoid(np.array([0.0]), nav, kin, mask, cfg)[0] == 1  # clear: go east
    kin[0, 0, :] = [14.0, 0.0, -2.5, 0.0, 4.0, TokenType.OBSTACLE_SURFACE, 1.0]  # static: rel_v = -own v
    mask[0, 0] = True
    a = avoid(np.array([0.0]), nav, kin, mask, cfg)[0]
    assert a in (3, 7)  # NE and SE pass 3.9 m from its edge (under the clearance): N or S are the nearest clear
    kin[0, 0, 2:4] = [-2.5, -3.0]  # the same contact drifting south fast: north is now the way out
    assert avoid(np.array([0.0]), nav, kin, mask, cfg)[0] in (2, 3)


def test_block_regions_partition_the_grid_equally():
    for n in (1, 4, 8, 6):
        cfg = make_config("complex", n_usv=n)
        reg = block_regions(cfg)
        assert reg.shape == (n, *cfg.grid_shape)
        assert np.all(reg.sum(axis=0) == 1)
        sizes = reg.sum(axis=(1, 2))
        assert sizes.max() - sizes.min() <= max(sizes) * 0.1


def _frame(usv: int, nav: np.ndarray, kin: np.ndarray, mask: np.ndarray) -> EntityFrame:
    k = np.zeros((N_TOKENS, N_KIN), np.float32)
    m = np.zeros(N_TOKENS, bool)
    t = np.full(N_TOKENS, TokenType.PAD, np.uint8)
    k[0], m[0], t[0] = 0, True, TokenType.SELF
    n = int(mask.sum())
    k[1 : 1 + n] = kin[mask]
    m[1 : 1 + n] = True
    t[1 : 1 + n] = kin[mask][:, 5]
    return EntityFrame(
        usv=usv, seq=0, stamp_s=0.0, feature_spec="test", flags=0, features=np.zeros(4, np.float32),
        kinematics=k, mask=m, types=t, nav=nav.astype(np.float32), coverage_crop=np.zeros((16, 16), np.float32),
        stream_stamps_s=np.zeros(4), coverage_global=np.zeros((2, 24, 24), np.float32),
    )


@pytest.mark.parametrize("cls", [Boustrophedon, Frontier])
def test_decide_on_entity_frames_matches_the_in_sim_path(cls):
    cfg = make_config("simple")
    sim = BatchedSim(cfg, batch=1, seed=2, sensors=("nav", "radar", "sonar"))
    in_sim, on_frames = cls(cfg, batch=1), cls(cfg, batch=1)
    for _ in range(40):
        nav, kin, mask = sim.vessel_view()
        a_sim = in_sim.act_sim(sim)[0]
        a_frames = on_frames.decide([_frame(i, nav[i], kin[i], mask[i]) for i in range(cfg.n_usv)], tracked=False)  # the sim's view: untracked
        assert np.array_equal(a_sim, a_frames)
        sim.step(a_sim[None])


def test_decide_refuses_frames_from_an_unknown_vessel():
    cfg = make_config("simple")
    with pytest.raises(ValueError, match="usv 9"):
        Frontier(cfg).decide([_frame(9, np.zeros(7), np.zeros((15, N_KIN)), np.zeros(15, bool))])


def _contact_frame(cfg, v_over_ground: tuple[float, float]):
    """A vessel at rest at (100, 100) heading east with one surface contact 20 m east, moving at `v_over_ground`."""
    nav = np.array([[100.0, 100.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    kin = np.zeros((1, N_TOKENS, N_KIN))
    mask = np.zeros((1, N_TOKENS), dtype=bool)
    kin[0, 0] = [20.0, 0.0, v_over_ground[0], v_over_ground[1], 6.0, TokenType.OBSTACLE_SURFACE, 1.0]  # own v = 0: rel_v = v
    mask[0, 0] = True
    return nav, kin, mask


def test_frontier_closes_a_still_contacts_cells_for_good_and_a_drifting_ones_only_while_there():
    cfg = make_config("simple")
    cell = (int(100 // cfg.cell_m), int(120 // cfg.cell_m))  # (row, col) under the contact
    for v, for_good in (((0.0, 0.0), True), ((0.5, 0.0), False)):
        planner = Frontier(cfg)
        nav, kin, mask = _contact_frame(cfg, v)
        planner.act(np.array([0]), nav, kin, mask)
        assert (planner.blocked[0][cell] or planner.occupied[0][cell])  # closed now, either way
        assert planner.blocked[0][cell] == for_good
        planner.act(np.array([0]), nav, kin, np.zeros_like(mask))  # the contact is gone from the frame
        assert planner.blocked[0][cell] == for_good and not planner.occupied[0][cell]
        assert planner.still[0][cell] == for_good  # routes keep clear of a moored hazard's cells for good
    untracked = Frontier(cfg)  # the sim's own view has no velocities: every contact looks still, none is taken as moored
    untracked.act(np.array([0]), *_contact_frame(cfg, (0.0, 0.0)), tracked=False)
    assert untracked.blocked[0][cell] and not untracked.still.any()


def test_frontier_aims_into_open_water_not_along_the_edge_of_its_swath():
    cfg = make_config("simple", n_usv=1)
    planner = Frontier(cfg)
    H, W = cfg.grid_shape
    planner.belief[0, : H // 2] = True  # the south half is covered; the vessel sits on its edge heading north
    nav = np.array([[100.0, H // 2 * cfg.cell_m - 2.5, np.pi / 2, 0.0, 2.5, 0.0, 1.0]])
    open_ = (~planner.belief[0] & ~planner.blocked[0]).reshape(1, -1)
    target = planner._choose(np.array([0]), nav, open_)[0]
    row = target // W
    assert row >= H // 2 + 1  # not the first open row, which a swath centred there half wastes on covered water
    assert planner._swath_gain(open_)[0, target] == 9


def test_frontier_routes_round_an_obstacle_that_walls_it_in_against_a_quay():
    """A still contact 5 m off the north quay, the vessel in the gap east of it, the open water west of it.

    Heading straight for the target, reactive avoidance turns it back every step until the
    target is given up (here it shuttles north-south for 6 steps first; in a held-out episode
    it shuttled along that quay for 100); routing over the grid round the contact's hazard
    cells takes it south about the contact at once and on west.
    """
    cfg = make_config("complex", n_usv=1)
    planner = Frontier(cfg)
    H, W = cfg.grid_shape
    planner.belief[0] = True
    planner.belief[0, H - 6 :, : int(150 // cfg.cell_m)] = False  # open water only in the north-west
    obstacle, radius = np.array([202.0, 288.0]), 7.2
    pos, heading = np.array([217.0, 294.0]), np.pi
    for _ in range(14):
        v = 2.5 * np.array([np.cos(heading), np.sin(heading)])
        nav = np.array([[pos[0], pos[1], heading, 2.5, v[0], v[1], 1.0]])
        kin = np.zeros((1, N_TOKENS - 1, N_KIN))
        mask = np.zeros((1, N_TOKENS - 1), dtype=bool)
        rel = obstacle - pos
        if np.hypot(*rel) < 30.0:
            kin[0, 0] = [rel[0], rel[1], -v[0], -v[1], radius, TokenType.OBSTACLE_SURFACE, 1.0]
            mask[0, 0] = True
        a = int(planner.act(np.array([0]), nav, kin, mask)[0])
        heading = float(np.arctan2(*ACTION_DIRS[a][::-1])) if a else heading
        pos = np.clip(pos + 5.0 * ACTION_DIRS[a], 3.0, cfg.map_w - 3.0)
        assert np.hypot(*(pos - obstacle)) > radius + cfg.usv_radius  # never through it
        if pos[0] < obstacle[0] - radius - 5.0:
            break
    assert pos[0] < obstacle[0] - radius - 5.0, f"still east of the contact at {pos}"


def test_route_field_is_the_exact_8_connected_travel_cost():
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    rng = np.random.default_rng(0)
    H, W, cell = 18, 25, 5.0
    cost = np.where(rng.random((2, H, W)) < 0.3, 10.0, 1.0)  # a maze of hazard cells
    src = np.array([[2, 3], [15, 20]])
    field = route_field(cost, src, cell)
    r, c = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    for a in range(2):
        rows, cols, w = [], [], []
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                ok = bool(dy or dx) & (r + dy >= 0) & (r + dy < H) & (c + dx >= 0) & (c + dx < W)
                rows.append((r * W + c)[ok])
                cols.append(((r + dy) * W + c + dx)[ok])
                w.append(cell * np.hypot(dy, dx) * cost[a][r[ok] + dy, c[ok] + dx])  # entering the cell costs its cost
        graph = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(H * W, H * W)).tocsr()
        ref = dijkstra(graph, indices=src[a, 0] * W + src[a, 1]).reshape(H, W)
        np.testing.assert_allclose(field[a], ref, atol=1e-9)


def test_frontier_keeps_deciding_through_a_nav_dropout():
    cfg = make_config("complex", n_usv=2)
    planner = Frontier(cfg)
    nav = np.array([[100.0, 100.0, 0.5, 2.5, 2.0, 1.0, 1.0], [np.nan, np.nan, np.nan, np.nan, np.nan, np.nan, 0.0]])
    kin = np.zeros((2, N_TOKENS - 1, N_KIN))
    mask = np.zeros((2, N_TOKENS - 1), dtype=bool)
    for _ in range(3):
        actions = planner.act(np.array([0, 1]), nav, kin, mask)
        assert actions.shape == (2,) and np.all((actions >= 0) & (actions < 9))
