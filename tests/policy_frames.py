"""Entity frames for the policy tests, in perception's conventions (token 0 = Self, ground velocity)."""

from __future__ import annotations

import numpy as np

from protocol.messages import GLOBAL_CHANNELS, GLOBAL_SIZE, N_KIN, N_TOKENS, NAV_COLUMNS, EntityFrame, TokenType

SPEC = "spec-test"
DIMS = {"vision": 16, "sonar": 8, "state": 8}


def make_frame(
    usv: int = 0,
    seq: int = 0,
    contacts=(),
    own_v=(0.0, 0.0),
    xy=(100.0, 100.0),
    flags: int = 0,
    spec: str = SPEC,
    width: int | None = None,
    seed: int = 0,
    crop: np.ndarray | None = None,
) -> EntityFrame:
    """contacts: (x, y, ground vx, ground vy, radius, type) relative to Self."""
    rng = np.random.default_rng(seed)
    kin = np.zeros((N_TOKENS, N_KIN), np.float32)
    mask = np.zeros(N_TOKENS, bool)
    types = np.full(N_TOKENS, int(TokenType.PAD), np.uint8)
    kin[0] = (0, 0, *own_v, 2.0, TokenType.SELF, 1)
    mask[0], types[0] = True, TokenType.SELF
    for i, (x, y, vx, vy, r, t) in enumerate(contacts, start=1):
        kin[i] = (x, y, vx - own_v[0], vy - own_v[1], r, t, 1)
        mask[i], types[i] = True, t
    nav = np.zeros(len(NAV_COLUMNS), np.float32)
    nav[:2], nav[4:6] = xy, own_v
    return EntityFrame(
        usv=usv,
        seq=seq,
        stamp_s=2.0 * seq,
        feature_spec=spec,
        flags=flags,
        features=rng.standard_normal(width if width is not None else sum(DIMS.values())).astype(np.float32),
        kinematics=kin,
        mask=mask,
        types=types,
        nav=nav,
        coverage_crop=crop if crop is not None else np.zeros((16, 16), np.float32),
        stream_stamps_s=np.full(4, 2.0 * seq),
        coverage_global=np.zeros((GLOBAL_CHANNELS, GLOBAL_SIZE, GLOBAL_SIZE), np.float32),
    )


def random_frame(rng: np.random.Generator, usv: int = 0, seq: int = 0) -> EntityFrame:
    n = int(rng.integers(0, 12))
    contacts = [(*rng.uniform(-30, 30, 2), *rng.uniform(-3, 3, 2), float(rng.uniform(1, 6)), int(rng.choice([1, 2, 3]))) for _ in range(n)]
    crop = rng.choice([0.0, 1.0, -1.0], size=(16, 16)).astype(np.float32)
    return make_frame(usv, seq, contacts, own_v=tuple(rng.uniform(-2, 2, 2)), seed=int(rng.integers(1 << 30)), crop=crop)
