"""The global view (entity frame v2): exact block sums, the whole harbour in view, one rule in every lane, the network reads it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from protocol.codec import decode, encode
from protocol.messages import GLOBAL_CHANNELS, GLOBAL_SIZE, EntityFrame
from services.perception.entities import ROW_SUM_MIN_GRIDS, CoverageBelief, RegionSums, global_block_cells, global_views
from services.perception.error_model import BatchedCoverageBelief, ErrorModelConfig, ErrorPerception
from services.perception.truth_frames import TruthPerception
from services.policy.model import AgentConfig, build_agent, frames_to_batch
from services.sim.config import make_config
from services.sim.core import BatchedSim
from tests.policy_frames import DIMS, make_frame


def reference_view(grid_HW: np.ndarray, x: float, y: float, cell_m: float, size: int, region_HW: np.ndarray | None = None) -> np.ndarray:
    """The definition, cell by cell: block (i, j) holds the cells r0 + i·k … r0 + (i+1)·k − 1 (and columns alike)."""
    H, W = grid_HW.shape
    k = global_block_cells(H, W, size)
    r0 = int(np.floor(y / cell_m)) - (size // 2) * k - k // 2
    c0 = int(np.floor(x / cell_m)) - (size // 2) * k - k // 2
    out = np.zeros((3, size, size))
    for i in range(size):
        for j in range(size):
            for r in range(r0 + i * k, r0 + (i + 1) * k):
                for c in range(c0 + j * k, c0 + (j + 1) * k):
                    if 0 <= r < H and 0 <= c < W:
                        out[0, i, j] += 1.0 - grid_HW[r, c]
                        out[1, i, j] += 1.0
                        out[2, i, j] += 0.0 if region_HW is None else float(region_HW[r, c])
    return out / (k * k)


@pytest.mark.parametrize("shape", [(60, 60), (40, 40), (7, 13)])
@pytest.mark.parametrize("n_grids", [5, ROW_SUM_MIN_GRIDS + 3])  # one grid's NumPy sums, and the many grids' per-row / per-column adds
def test_block_sums_match_the_cell_by_cell_definition(shape, n_grids):
    rng = np.random.default_rng(sum(shape))
    H, W = shape
    grids = (rng.random((n_grids, H, W)) < 0.4).astype(np.float32)
    regions = rng.random((n_grids, H, W)) < 0.3
    xy = np.column_stack([rng.uniform(-10, W * 5 + 10, n_grids), rng.uniform(-10, H * 5 + 10, n_grids)])
    got = global_views(grids, xy, 5.0, size=12, region_BHW=regions)
    bare = global_views(grids, xy, 5.0, size=12)
    for b in range(n_grids):
        np.testing.assert_allclose(got[b], reference_view(grids[b], *xy[b], 5.0, 12, regions[b]), atol=1e-6)
        np.testing.assert_allclose(bare[b], reference_view(grids[b], *xy[b], 5.0, 12), atol=1e-6)  # no region: channel 2 zeros


def test_region_sums_summed_once_give_the_same_views_and_refuse_a_mismatch():
    """A fleet's regions summed once (`RegionSums`, grid b·N + i reading vessel i's) give the views the masks give."""
    from protocol.coverage import home_regions

    rng = np.random.default_rng(3)
    masks = home_regions(4, 300.0, 300.0, 5.0)  # (4, 60, 60)
    grids = (rng.random((8, 60, 60)) < 0.5).astype(np.float32)
    xy = rng.uniform(0.0, 300.0, (8, 2))
    sums = RegionSums(masks, np.tile(np.arange(4), 2))
    np.testing.assert_array_equal(global_views(grids, xy, 5.0, region_BHW=sums), global_views(grids, xy, 5.0, region_BHW=np.tile(masks, (2, 1, 1))))
    with pytest.raises(ValueError, match="regions of 4 grids"):
        global_views(grids, xy, 5.0, region_BHW=RegionSums(masks))  # 4 regions for 8 grids
    with pytest.raises(ValueError, match="pick rows"):
        RegionSums(masks, [0, 4])


def test_every_lane_shows_each_vessel_its_own_home_region():
    """Channel 2 is the vessel's home region (`home_regions`, from its index and the fleet's size): the regions of
    a fleet tile the harbour, so at one position the vessels' channel 2 views add up to its channel 1."""
    from protocol.coverage import home_regions
    from services.perception.pipeline import PerceptionPipeline

    cfg = make_config("complex")
    regions = home_regions(cfg.n_usv, cfg.map_w, cfg.map_h, cfg.cell_m)
    assert regions.sum(0).max() == 1 and regions.sum(0).min() == 1 and len({int(r.sum()) for r in regions}) == 1
    grid = np.zeros((cfg.n_usv, *regions.shape[1:]), np.float32)
    at = np.full((cfg.n_usv, 2), 150.0)
    views = global_views(grid, at, cfg.cell_m, region_BHW=regions)
    np.testing.assert_allclose(views[:, 2].sum(0), views[0, 1], atol=1e-6)
    model = BatchedCoverageBelief(1, cfg.n_usv, cfg.map_w, cfg.map_h, cfg.cell_m, cfg.swath_radius)
    np.testing.assert_allclose(model.global_views(at[None])[0], views, atol=1e-6)
    from services.perception.encoders import load_encoder_bundle

    encoders = load_encoder_bundle(runtime="numpy")
    for i in range(cfg.n_usv):  # the vessel's perception: its own region
        np.testing.assert_array_equal(PerceptionPipeline(i, cfg.n_usv, cfg, encoders).region, regions[i])
    truth = TruthPerception(cfg)
    np.testing.assert_array_equal(truth.regions, regions)


def test_the_whole_harbour_is_in_view_from_every_corner_and_the_own_cell_is_central():
    H = W = 60  # the complex harbour: 300 m of 5 m cells
    grid = np.zeros((1, H, W), np.float32)
    k = global_block_cells(H, W)
    for x, y in [(0.1, 0.1), (299.9, 0.1), (0.1, 299.9), (299.9, 299.9), (150.0, 150.0)]:
        v = global_views(grid, np.array([[x, y]]), 5.0)[0]
        assert v.shape == (GLOBAL_CHANNELS, GLOBAL_SIZE, GLOBAL_SIZE)
        assert v[1].sum() * k * k == pytest.approx(H * W)  # every harbour cell lies in some block
        assert v[1, GLOBAL_SIZE // 2, GLOBAL_SIZE // 2] > 0  # the vessel's own block is in the harbour
    grid[0, :30] = 1.0  # the southern half covered: the work left is north of a vessel at the centre
    v = global_views(grid, np.array([[150.0, 150.0]]), 5.0)[0]
    rows = v[0].sum(1)
    assert rows[: GLOBAL_SIZE // 2].sum() == 0 and rows[GLOBAL_SIZE // 2 :].sum() * k * k == pytest.approx(30 * 60)


def test_a_vessel_without_a_position_sees_nothing_and_nan_never_leaks():
    grid = np.zeros((2, 60, 60), np.float32)
    v = global_views(grid, np.array([[np.nan, 10.0], [np.inf, np.inf]]), 5.0)
    assert np.all(v == 0.0)


def test_batched_belief_errorless_model_and_truth_frames_give_the_same_view():
    cfg = make_config("complex")
    sim = BatchedSim(cfg, batch=2, seed=3, sensors=False)
    sim.reset(seed=3)
    model = ErrorPerception(cfg, 2, ErrorModelConfig.zero(), seed=0)
    model.reset(0)
    truth = TruthPerception(cfg)
    truth.reset()
    rng = np.random.default_rng(0)
    for _ in range(6):
        cols = model.step(sim)
        frames = truth.step_truth(sim, b=1)
        for i, f in enumerate(frames):
            np.testing.assert_allclose(cols["global"][1, i], f.coverage_global, atol=1e-6)
        sim.step(rng.integers(0, 9, (2, cfg.n_usv)))
    belief = BatchedCoverageBelief(1, 2, cfg.map_w, cfg.map_h, cfg.cell_m, cfg.swath_radius)
    single = CoverageBelief(cfg.map_w, cfg.map_h, cfg.cell_m, cfg.swath_radius)
    pts = np.array([[[[40.0, 60.0]], [[200.0, 250.0]]]])
    belief.mark(pts, np.ones((1, 2, 1), bool))
    single.mark(pts[0, 1])
    np.testing.assert_allclose(
        belief.global_views(np.array([[[1.0, 2.0], [120.0, 80.0]]]))[0, 1], single.global_at(120.0, 80.0, region_HW=belief.regions[1])
    )


def test_frame_round_trips_and_the_network_reads_the_view():
    rng = np.random.default_rng(1)
    f = dataclasses.replace(make_frame(contacts=[(5.0, 3.0, 0.0, 0.0, 2.0, 2)]), coverage_global=rng.random((GLOBAL_CHANNELS, GLOBAL_SIZE, GLOBAL_SIZE)).astype(np.float32))
    back = decode(encode(f), EntityFrame)
    np.testing.assert_array_equal(back.coverage_global, f.coverage_global)
    torch.manual_seed(0)
    for variant in ("ggt", "mlp"):
        agent = build_agent(variant, AgentConfig(feature_dims=DIMS, d_model=32, n_layers=1)).eval()
        other = dataclasses.replace(f, coverage_global=np.zeros_like(f.coverage_global))
        with torch.no_grad():
            q = agent(frames_to_batch([f, other]))
        assert not torch.allclose(q[0], q[1]), variant  # the view changes the decision's inputs


def test_a_bundle_config_saved_before_the_view_loads_without_it():
    cfg = AgentConfig(d_model=32, n_layers=1)
    old = {k: v for k, v in cfg.to_dict().items() if k not in ("use_global", "global_channels", "global_size")}
    loaded = AgentConfig.from_dict(old)
    assert loaded.use_global is False
    agent = build_agent("ggt", loaded)
    assert not any(k.startswith("embed.global_mlp") for k in agent.state_dict())
    assert AgentConfig.from_dict(cfg.to_dict()).use_global is True


def test_a_two_channel_bundle_reads_three_channel_frames_and_a_three_channel_one_refuses_two():
    """Bundles trained before the home-region channel keep working on today's frames (their first two channels);
    a network that needs the region refuses a frame without it by name, eager and in ONNX Runtime alike."""
    from services.policy import onnx_runtime

    rng = np.random.default_rng(4)
    frames = [dataclasses.replace(make_frame(seed=k), coverage_global=rng.random((GLOBAL_CHANNELS, GLOBAL_SIZE, GLOBAL_SIZE)).astype(np.float32)) for k in range(3)]
    old = build_agent("ggt", AgentConfig(feature_dims=dict(DIMS), global_channels=2)).eval()
    batch = frames_to_batch(frames)
    cut = {**batch, "global": batch["global"][:, :2]}
    with torch.no_grad():
        torch.testing.assert_close(old(batch), old(cut))
    sess = onnx_runtime.session(onnx_runtime.export_onnx(old))
    arrays = onnx_runtime.frames_to_arrays(frames)
    np.testing.assert_allclose(onnx_runtime.run(sess, arrays), old(cut).detach().numpy(), atol=1e-5)
    new = build_agent("ggt", AgentConfig(feature_dims=dict(DIMS))).eval()
    two = {**batch, "global": batch["global"][:, :2]}
    with pytest.raises(ValueError, match=r"global view is \(2, 24, 24\), this agent needs \(3, 24, 24\)"):
        new(two)
    sess3 = onnx_runtime.session(onnx_runtime.export_onnx(new))
    with pytest.raises(ValueError, match=r"global view is \(2, 24, 24\), this agent needs \(3, 24, 24\)"):
        onnx_runtime.run(sess3, {**arrays, "global": arrays["global"][:, :2]})


def test_the_convolutional_map_encoder_reads_both_maps_exports_and_old_configs_stay_linear():
    """`map_encoder="cnn"`: the crop and the view each change the decision, ONNX Runtime gives the eager Q-values, a
    config saved before the option loads as "linear" with today's weight names, and an unknown encoder is refused."""
    from services.policy import onnx_runtime

    rng = np.random.default_rng(7)
    frames = [dataclasses.replace(make_frame(seed=k), coverage_global=rng.random((GLOBAL_CHANNELS, GLOBAL_SIZE, GLOBAL_SIZE)).astype(np.float32)) for k in range(4)]
    torch.manual_seed(0)
    agent = build_agent("ggt", AgentConfig(feature_dims=dict(DIMS), d_model=32, n_layers=1, map_encoder="cnn")).eval()
    assert any(isinstance(m, torch.nn.Conv2d) for m in agent.modules())
    batch = frames_to_batch(frames)
    with torch.no_grad():
        q = agent(batch)
        no_view = agent({**batch, "global": torch.zeros_like(batch["global"])})
        flipped = agent({**batch, "crop": 1.0 - batch["crop"]})
    assert not torch.allclose(q, no_view) and not torch.allclose(q, flipped)
    sess = onnx_runtime.session(onnx_runtime.export_onnx(agent))
    np.testing.assert_allclose(onnx_runtime.run(sess, onnx_runtime.frames_to_arrays(frames)), q.numpy(), atol=1e-5)
    cfg = AgentConfig(d_model=32, n_layers=1)
    old = {k: v for k, v in cfg.to_dict().items() if k != "map_encoder"}
    linear = build_agent("ggt", AgentConfig.from_dict(old))
    assert AgentConfig.from_dict(old).map_encoder == "linear"
    assert {"embed.crop_proj.weight", "embed.global_mlp.0.weight"} <= set(linear.state_dict())
    with pytest.raises(ValueError, match="unknown map_encoder 'resnet'"):
        AgentConfig.from_dict({**cfg.to_dict(), "map_encoder": "resnet"})
