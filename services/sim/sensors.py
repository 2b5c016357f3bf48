"""Sensor rendering for every vessel of B worlds at once: nav, camera, sonar, radar.

Each renderer reads the world truth and the scenario's degradations and returns arrays
over (B, N, ...); ragged outputs (sonar points, contacts) are flat rows with an `offsets`
array of length B·N + 1 (rows of vessel a = b·N + i are `offsets[a]:offsets[a+1]`).
Frames: sonar points in the sensor frame (x forward, y left, z up); bearings relative to the
heading, counter-clockwise positive; camera column 0 is the left edge of the view.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.sim.config import ScenarioConfig
from services.sim.world import World, wrap_angle

IMG = 64
HORIZON_ROW = 28.0
"""Image row of the horizon: a little above the middle, so the sea near the bow shows."""
TEAMMATE_HEIGHT_M = 2.5  # hull plus mast and superstructure
OBSTACLE_HEIGHT_FRAC = 0.8  # pontoons, buoys and debris stand about their radius out of the water
NOISE_BANK = 16

_rows = np.arange(IMG, dtype=np.float32)
_SKY_TOP = np.array([95, 150, 210], np.float32)
_SKY_LOW = np.array([185, 205, 228], np.float32)
_SEA_NEAR = np.array([18, 48, 86], np.float32)
_SEA_FAR = np.array([46, 88, 124], np.float32)


def _background() -> np.ndarray:
    """(64, 3) colour per image row: sky gradient above the horizon, sea below."""
    t_sky = np.clip(_rows / HORIZON_ROW, 0, 1)[:, None]
    t_sea = np.clip((_rows - HORIZON_ROW) / (IMG - HORIZON_ROW), 0, 1)[:, None]
    sky = _SKY_TOP * (1 - t_sky) + _SKY_LOW * t_sky
    sea = _SEA_FAR * (1 - t_sea) + _SEA_NEAR * t_sea
    return np.where((_rows < HORIZON_ROW)[:, None], sky, sea).astype(np.float32)


BACKGROUND = _background()


@dataclass
class Ragged:
    """Flat rows (R, C) for B·N vessels, split by `offsets` (B·N + 1,)."""

    rows: np.ndarray
    offsets: np.ndarray

    def of(self, a: int) -> np.ndarray:
        return self.rows[self.offsets[a] : self.offsets[a + 1]]


def _ragged(agent: np.ndarray, rows: np.ndarray, n_agents: int) -> Ragged:
    order = np.argsort(agent, kind="stable")
    counts = np.bincount(agent, minlength=n_agents)
    offsets = np.zeros(n_agents + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    return Ragged(rows[order], offsets)


@dataclass
class SensorState:
    """What the sensors remember between samples (per episode)."""

    nav_est_BN2: np.ndarray  # last GPS/dead-reckoned position estimate
    sun_az_B: np.ndarray  # sun azimuth for glare
    obj_colour_BM3: np.ndarray  # colour of each obstacle
    noise_bank: np.ndarray  # (NOISE_BANK, 64, 64) int16 luminance noise, std camera_noise
    seq: dict[str, np.ndarray] = field(default_factory=dict)  # samples taken per stream (B, N)

    def worlds(self, lo: int, hi: int) -> SensorState:
        """The per-world state of worlds lo..hi-1 (views), sharing the noise bank."""
        return SensorState(self.nav_est_BN2[lo:hi], self.sun_az_B[lo:hi], self.obj_colour_BM3[lo:hi], self.noise_bank)


def new_sensor_state(cfg: ScenarioConfig, w: World, rng: np.random.Generator) -> SensorState:
    B, M = w.obs_r_BM.shape
    N = w.pos_BN2.shape[1]
    grey = rng.uniform(90, 200, size=(B, M, 1))
    tint = rng.uniform(0.7, 1.3, size=(B, M, 3))
    colours = np.clip(grey * tint * np.array([1.1, 0.85, 0.6]), 0, 255).astype(np.float32)  # rust / buoy hues
    return SensorState(
        nav_est_BN2=w.pos_BN2.copy(),
        sun_az_B=rng.uniform(-np.pi, np.pi, size=B),
        obj_colour_BM3=colours,
        noise_bank=np.round(rng.standard_normal((NOISE_BANK, IMG, IMG)) * cfg.camera_noise).astype(np.int16),
        seq={s: np.zeros((B, N), dtype=np.int64) for s in ("nav", "camera", "sonar", "radar")},
    )


# ----------------------------------------------------------------------------- nav


def render_nav(cfg: ScenarioConfig, w: World, st: SensorState, rng: np.random.Generator) -> np.ndarray:
    """(B, N, 8): x, y, heading, speed, vx, vy, energy (remaining fraction), gps_valid."""
    B, N = w.heading_BN.shape
    vel = w.vel_BN2 + rng.normal(0.0, cfg.velocity_sigma, (B, N, 2))
    fix = w.pos_BN2 + rng.normal(0.0, cfg.gps_sigma, (B, N, 2))
    valid = np.ones((B, N), dtype=bool)
    if cfg.multipath_radius_min > 0 and w.obs_r_BM.shape[1]:
        big = w.obs_r_BM >= cfg.multipath_radius_min
        edge = np.linalg.norm(w.pos_BN2[:, :, None] - w.obs_pos_BM2[:, None], axis=-1) - w.obs_r_BM[:, None]
        near = ((edge < cfg.multipath_range) & big[:, None]).any(axis=2)
        valid = ~(near & (rng.random((B, N)) < cfg.multipath_prob))
    dead_reckoned = st.nav_est_BN2 + vel * cfg.dt * cfg.nav_period
    est = np.where(valid[..., None], fix, dead_reckoned)
    st.nav_est_BN2 = est
    heading = wrap_angle(w.heading_BN + rng.normal(0.0, cfg.heading_sigma, (B, N)))
    energy = np.clip(1.0 - w.energy_used_BN / cfg.energy_capacity, 0.0, 1.0)
    return np.concatenate(
        [est, heading[..., None], np.linalg.norm(vel, axis=-1, keepdims=True), vel, energy[..., None], valid[..., None]],
        axis=-1,
    )


# ----------------------------------------------------------------------------- shared geometry


def _surface_objects(cfg: ScenarioConfig, w: World, st: SensorState):
    """Surface obstacles and teammates: pos (B,O,2), radius (B,O), height (B,O), colour (B,O,3), surface (B,O)."""
    B, N = w.heading_BN.shape
    pos = np.concatenate([w.obs_pos_BM2, w.pos_BN2], axis=1)
    r = np.concatenate([w.obs_r_BM, np.full((B, N), cfg.usv_radius)], axis=1)
    h = np.concatenate([w.obs_r_BM * OBSTACLE_HEIGHT_FRAC, np.full((B, N), TEAMMATE_HEIGHT_M)], axis=1)
    team_col = np.broadcast_to(np.array([235, 235, 240], np.float32), (B, N, 3))
    col = np.concatenate([st.obj_colour_BM3, team_col], axis=1)
    surface = np.concatenate([~w.obs_sub_BM, np.ones((B, N), dtype=bool)], axis=1)
    return pos, r, h, col, surface


def _not_self(B: int, N: int, M: int) -> np.ndarray:
    """(1, N, M + N) False where the target is the observing vessel itself."""
    mask = np.ones((1, N, M + N), dtype=bool)
    mask[0, np.arange(N), M + np.arange(N)] = False
    return mask


def _relative(w: World, pos_BO2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range (B,N,O) and bearing relative to each vessel's heading (B,N,O) of every target."""
    rel = pos_BO2[:, None, :, :] - w.pos_BN2[:, :, None, :]
    d = np.hypot(rel[..., 0], rel[..., 1])
    bearing = wrap_angle(np.arctan2(rel[..., 1], rel[..., 0]) - w.heading_BN[..., None])
    return d, bearing


# ----------------------------------------------------------------------------- radar


def render_radar(cfg: ScenarioConfig, w: World, st: SensorState, rng: np.random.Generator, on_BN: np.ndarray) -> Ragged:
    """Surface contacts within range: rows (range m, bearing rad, radius m)."""
    B, N = w.heading_BN.shape
    M = w.obs_r_BM.shape[1]
    pos, r, _, _, surface = _surface_objects(cfg, w, st)
    d, brg = _relative(w, pos)
    seen = (d < cfg.radar_range) & surface[:, None, :] & _not_self(B, N, M) & on_BN[..., None]
    seen &= rng.random(seen.shape) >= cfg.radar_miss_prob
    b, i, t = np.nonzero(seen)
    rows = np.stack(
        [
            np.maximum(d[b, i, t] + rng.normal(0, cfg.radar_range_sigma, b.size), 0.0),
            wrap_angle(brg[b, i, t] + rng.normal(0, cfg.radar_bearing_sigma, b.size)),
            r[b, t],
        ],
        axis=1,
    ).astype(np.float32)
    return _ragged(b * N + i, rows, B * N)


# ----------------------------------------------------------------------------- sonar


def render_sonar(
    cfg: ScenarioConfig, w: World, rng: np.random.Generator, on_BN: np.ndarray, points: bool = True
) -> tuple[Ragged, Ragged]:
    """(points (x, y, z) in the sensor frame, contacts (range, bearing, radius) incl. ghosts).

    Obstacles (surface and submerged) and teammates' hulls in the 130° / 60 m fan echo from
    the arc facing the vessel; misses, ghost clusters and fish-school clutter per the scenario.
    """
    B, N = w.heading_BN.shape
    M = w.obs_r_BM.shape[1]
    K = cfg.sonar_points_per_target
    tpos = np.concatenate([w.obs_pos_BM2, w.pos_BN2], axis=1)
    tr = np.concatenate([w.obs_r_BM, np.full((B, N), cfg.usv_radius)], axis=1)
    tsub = np.concatenate([w.obs_sub_BM, np.zeros((B, N), dtype=bool)], axis=1)
    d, brg = _relative(w, tpos)
    half = np.arcsin(np.clip(tr[:, None, :] / np.maximum(d, 1e-6), 0, 1))
    seen = (d - tr[:, None, :] < cfg.sonar_range) & (np.abs(brg) < cfg.sonar_fov / 2 + half)
    seen &= _not_self(B, N, M) & on_BN[..., None]
    seen &= rng.random(seen.shape) >= cfg.sonar_miss_prob
    b, i, t = np.nonzero(seen)
    agent = b * N + i
    surf_range = np.maximum(d[b, i, t] - tr[b, t], 0.0)
    contacts = [
        np.stack(
            [
                surf_range + rng.normal(0, cfg.sonar_range_sigma, b.size),
                wrap_angle(brg[b, i, t] + rng.normal(0, cfg.sonar_bearing_sigma, b.size)),
                tr[b, t],
            ],
            axis=1,
        )
    ]
    contact_agent = [agent]
    ghost = rng.random(b.size) < cfg.sonar_ghost_prob
    g_agent = agent[ghost]
    g_rng = rng.uniform(5.0, cfg.sonar_range, g_agent.size)
    g_brg = rng.uniform(-cfg.sonar_fov / 2, cfg.sonar_fov / 2, g_agent.size)
    g_r = rng.uniform(1.5, 4.0, g_agent.size)
    contacts.append(np.stack([g_rng, g_brg, g_r], axis=1))
    contact_agent.append(g_agent)
    contact_rows = np.concatenate(contacts).astype(np.float32)
    contact_rag = _ragged(np.concatenate(contact_agent), contact_rows, B * N)
    if not points:
        return Ragged(np.zeros((0, 3), np.float32), np.zeros(B * N + 1, np.int64)), contact_rag

    # True echoes: K points on the visible arc of each target circle, computed in the sensor
    # frame in float32 (the bulk of the sonar's cost).
    P = b.size
    f32 = np.float32
    hd = w.heading_BN[b, i]
    rel = tpos[b, t] - w.pos_BN2[b, i]  # (P, 2) target centre relative to the vessel, world axes
    cx = (np.cos(hd) * rel[:, 0] + np.sin(hd) * rel[:, 1]).astype(f32)[:, None]  # sensor frame
    cy = (-np.sin(hd) * rel[:, 0] + np.cos(hd) * rel[:, 1]).astype(f32)[:, None]
    r = tr[b, t].astype(f32)[:, None]
    back = np.arctan2(-cy, -cx)  # direction from the target centre back to the sensor
    vis = np.arccos(np.clip(r / np.maximum(d[b, i, t].astype(f32)[:, None], 1e-6), 0, 1))
    phi = back + (2 * rng.random((P, K), dtype=f32) - 1) * vis
    xs = cx + r * np.cos(phi)
    ys = cy + r * np.sin(phi)
    sub = tsub[b, t][:, None]
    z_lo = np.where(sub, -cfg.submerged_depth - 2.5, -1.5).astype(f32)
    z_hi = np.where(sub, -cfg.submerged_depth, 0.5).astype(f32)
    z = z_lo + (z_hi - z_lo) * rng.random((P, K), dtype=f32)
    # Range and bearing noise, applied along and across the ray (bearing noise is small).
    rho = np.sqrt(xs * xs + ys * ys)
    ux, uy = xs / np.maximum(rho, 1e-6), ys / np.maximum(rho, 1e-6)
    d_rng = rng.standard_normal((P, K), dtype=f32) * f32(cfg.sonar_range_sigma)
    d_brg = rng.standard_normal((P, K), dtype=f32) * f32(cfg.sonar_bearing_sigma) * rho
    xyz = [np.stack([xs + d_rng * ux - d_brg * uy, ys + d_rng * uy + d_brg * ux, z], axis=-1).reshape(-1, 3)]
    pts_agent = [np.repeat(agent, K)]

    def polar_to_xyz(rng_m: np.ndarray, brg: np.ndarray, zz: np.ndarray) -> np.ndarray:
        return np.stack([rng_m * np.cos(brg), rng_m * np.sin(brg), zz], axis=-1).reshape(-1, 3).astype(f32)

    # Ghost clusters: dense like a real target (they survive a clutter filter), at random places.
    G = g_agent.size
    if G:
        gx = g_rng[:, None] + rng.normal(0, 1, (G, K)) * g_r[:, None] / 2
        gb = g_brg[:, None] + rng.normal(0, 1, (G, K)) * (g_r / g_rng)[:, None] / 2
        xyz.append(polar_to_xyz(gx, gb, rng.uniform(-3.0, 0.0, (G, K))))
        pts_agent.append(np.repeat(g_agent, K))
    # Fish schools: loose clusters of few points (a DBSCAN with min_points ~50 drops them).
    C, Q = cfg.sonar_clutter_clusters, cfg.sonar_clutter_points
    if C and Q:
        pinged = np.flatnonzero(on_BN.ravel())
        f_agent = np.repeat(pinged, C)
        F = f_agent.size
        f_rng = rng.uniform(5.0, cfg.sonar_range, F)
        f_brg = rng.uniform(-cfg.sonar_fov / 2, cfg.sonar_fov / 2, F)
        fr = f_rng[:, None] + rng.normal(0, 2.5, (F, Q))
        fb = f_brg[:, None] + rng.normal(0, 2.5, (F, Q)) / f_rng[:, None]
        xyz.append(polar_to_xyz(fr, fb, rng.uniform(-8.0, -2.0, (F, Q))))
        pts_agent.append(np.repeat(f_agent, Q))
    pts = np.concatenate(xyz)
    all_agent = np.concatenate(pts_agent)
    # Inside the fan: range <= max and |bearing| <= fov/2 (< 90 deg, so x > 0 and |y| <= x tan).
    x, y = pts[:, 0], pts[:, 1]
    keep = (x * x + y * y <= cfg.sonar_range**2) & (x > 0) & (np.abs(y) <= x * np.tan(cfg.sonar_fov / 2))
    return _ragged(all_agent[keep], pts[keep], B * N), contact_rag


# ----------------------------------------------------------------------------- camera


CAMERA_CHUNK_VESSELS = 64
"""Render this many vessels' frames at a time: their 64x64x3 buffers stay in cache (3x faster at B=64)."""


def render_cameras(cfg: ScenarioConfig, w: World, st: SensorState, rng: np.random.Generator) -> np.ndarray:
    """(B, N, 64, 64, 3) uint8: `render_camera` over chunks of worlds."""
    B, N = w.heading_BN.shape
    step = max(1, CAMERA_CHUNK_VESSELS // N)
    if step >= B:
        return render_camera(cfg, w, st, rng)
    return np.concatenate([render_camera(cfg, w.worlds(lo, lo + step), st.worlds(lo, lo + step), rng) for lo in range(0, B, step)])


def render_camera(cfg: ScenarioConfig, w: World, st: SensorState, rng: np.random.Generator) -> np.ndarray:
    """(B, N, 64, 64, 3) uint8 forward views: sky, sea, surface obstacles and teammates.

    Each visible object spans the image columns of its angular width; per column the
    nearest one is drawn from its top down to its waterline (a z-buffer over columns).
    """
    B, N = w.heading_BN.shape
    M = w.obs_r_BM.shape[1]
    A = B * N
    fov = cfg.camera_fov
    pos, r, h, col, surface = _surface_objects(cfg, w, st)
    d, brg = _relative(w, pos)
    alpha = np.arctan2(r[:, None, :], d)
    vis = surface[:, None, :] & _not_self(B, N, M) & (d < cfg.camera_range) & (np.abs(brg) < fov / 2 + alpha)
    b, i, o = np.nonzero(vis)
    px_per_rad = IMG / fov
    centre = (fov / 2 - brg[b, i, o]) * px_per_rad - 0.5
    half = alpha[b, i, o] * px_per_rad
    lo = np.maximum(np.ceil(centre - half), 0).astype(np.int64)
    hi = np.minimum(np.floor(centre + half), IMG - 1).astype(np.int64)
    n_cols = np.maximum(hi - lo + 1, 0)
    pair = np.repeat(np.arange(b.size), n_cols)
    first = np.repeat(np.cumsum(n_cols) - n_cols, n_cols)
    column = lo[pair] + np.arange(pair.size) - first
    slot = (b[pair] * N + i[pair]) * IMG + column
    # z-buffer: the nearest pair per (vessel, column) via one min over (depth_cm, pair) keys.
    depth_cm = np.minimum(d[b, i, o] * 100, 2**30).astype(np.int64)
    key = np.full(A * IMG, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(key, slot, (depth_cm[pair] << 24) | pair)
    hit = key != np.iinfo(np.int64).max
    win = np.where(hit, key & (2**24 - 1), 0)
    dn = np.where(hit, d[b, i, o][win] if b.size else 1.0, 1.0)
    hn = h[b, o][win] if b.size else np.zeros(A * IMG)
    f = (IMG / 2) / np.tan(fov / 2)
    top = np.where(hit, HORIZON_ROW - f * (hn - cfg.camera_height) / dn, np.inf).reshape(A, 1, IMG)
    bottom = np.where(hit, HORIZON_ROW + f * cfg.camera_height / dn, -np.inf).reshape(A, 1, IMG)
    colour = col[b, o][win] if b.size else np.zeros((A * IMG, 3), np.float32)
    haze = (np.minimum(dn / cfg.camera_range, 1.0) * 0.6)[:, None]
    colour = (colour * (1 - haze) + _SKY_LOW * haze).reshape(A, 1, IMG, 3)
    background = BACKGROUND
    if cfg.camera_turbidity > 0:  # contrast loss is linear, so apply it to the palette, not the pixels
        t = cfg.camera_turbidity
        colour, background = colour * (1 - t) + 128.0 * t, background * (1 - t) + 128.0 * t
    rows = _rows[None, :, None]
    in_obj = (rows >= top - 0.5) & (rows <= bottom)  # (A, 64, 64)
    img = np.array(np.broadcast_to(background.astype(np.int16)[None, :, None, :], (A, IMG, IMG, 3)))
    np.copyto(img, np.broadcast_to(colour.astype(np.int16), img.shape), where=in_obj[..., None])

    # Additive degradations on one (A, 64, 64) luminance field: sun glare and sensor noise.
    field = None
    if cfg.camera_glare > 0:
        sun = wrap_angle(st.sun_az_B[:, None] - w.heading_BN).reshape(A)
        xs = (fov / 2 - sun) * px_per_rad
        cols = np.arange(IMG, dtype=np.float32)[None, :]
        gx = np.exp(-((cols - xs[:, None]) ** 2) / (2 * 9.0**2)).astype(np.float32)
        streak = np.exp(-((cols - xs[:, None]) ** 2) / (2 * 2.5**2)).astype(np.float32)
        gy = np.exp(-((_rows - (HORIZON_ROW - 6)) ** 2) / (2 * 10.0**2)).astype(np.float32)
        sea = ((_rows > HORIZON_ROW) * 0.6).astype(np.float32)
        glare = gx[:, None, :] * gy[None, :, None] + streak[:, None, :] * sea[None, :, None]
        field = (cfg.camera_glare * 255.0 * glare).astype(np.int16)
    if cfg.camera_noise > 0:
        noise = _noise(st, rng.integers(0, NOISE_BANK, size=A), rng.integers(0, IMG, size=A))
        field = noise if field is None else field + noise
    if field is not None:
        img += field[..., None]
    if cfg.camera_tearing_prob > 0:
        torn = np.flatnonzero(rng.random(A) < cfg.camera_tearing_prob)
        if torn.size:
            row0 = rng.integers(8, IMG - 8, torn.size)
            shift = rng.integers(4, 17, torn.size)
            cols_i = np.arange(IMG)
            idx = np.where(_rows[None, :, None] >= row0[:, None, None], (cols_i + shift[:, None, None]) % IMG, cols_i)
            img[torn] = np.take_along_axis(img[torn], np.broadcast_to(idx[..., None], (torn.size, IMG, IMG, 3)), axis=2)
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8).reshape(B, N, IMG, IMG, 3)


def _noise(st: SensorState, pick: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """(A, 64, 64) int16 luminance noise per vessel from the bank, rolled by a random number of rows."""
    rows = (np.arange(IMG)[None, :] + shift[:, None]) % IMG  # (A, 64)
    return st.noise_bank[pick[:, None], rows]
