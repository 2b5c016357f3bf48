"""Calibrate the fast lane's perception-error model with the planners steering (docs/training.md, "Calibration").

`python -m services.mixer_trainer.calibrate_lane calibrate --scenario complex --episodes 8 --steps 150` is
`python -m services.perception.error_model calibrate` with the deployed frontier planner at hand: the `frontier`
and `mixed` (default) policies record episodes it steers. It lives here because the planners sit on a floor above
perception (docs/architecture.md), and the error model must not import them.
"""

from __future__ import annotations

import sys

import numpy as np

from services.perception.error_model import main as error_model_main


def frontier_steer(scenario_cfg):
    """The frontier planner as a vessel deploys it (Decider: failsafe + shield), acting on one world's N entity frames."""
    from services.mixer_trainer.evaluation import deployed_actions
    from services.policy.baselines import make_policy
    from services.policy.decide import BaselinePolicy

    planner = make_policy("frontier", scenario_cfg)
    act, reset = deployed_actions(BaselinePolicy("frontier", planner), scenario_cfg)
    planner.reset()
    reset()
    return lambda frames: np.asarray(act(frames), np.int64)


def main(argv: list[str] | None = None) -> int:
    return error_model_main(argv, steer=frontier_steer, prog="python -m services.mixer_trainer.calibrate_lane")


if __name__ == "__main__":
    sys.exit(main())
