"""The action space, defined once: hold, and a waypoint one step ahead on each of 8 compass headings.

Action 0 holds station; action k ≥ 1 heads `HEADINGS_RAD[k - 1]` = (k-1)·45° counter-clockwise
from east (E, NE, N, NW, W, SW, S, SE) at cruise speed. The sim's controller, the planners,
the shield and the policy's Q-head all read these names (docs/architecture.md §4, §11).
"""

from __future__ import annotations

import numpy as np

N_ACTIONS = 9
"""Hold, then waypoints one step ahead on E, NE, N, NW, W, SW, S, SE at cruise speed."""
ACTION_NAMES: tuple[str, ...] = ("hold", "E", "NE", "N", "NW", "W", "SW", "S", "SE")
HOLD = 0
"""Hold station: the waypoint is the vessel's own position."""
NO_ACTION = N_ACTIONS
"""A vessel's previous action before its first decision of an episode (an agent with `last_action` reads it)."""
HEADINGS_RAD = np.arange(N_ACTIONS - 1) * (np.pi / 4)
"""(8,) heading of move action k at index k - 1, radians counter-clockwise from east."""
ACTION_DIRS = np.concatenate([np.zeros((1, 2)), np.stack([np.cos(HEADINGS_RAD), np.sin(HEADINGS_RAD)], axis=1)])
"""(9, 2) unit direction per action; row 0 (hold) is zero."""
