"""The maritime simulator (docs/architecture.md §4).

One job: the world's truth — physics, sensors, rewards and episode metrics of B harbours at once.
Public seam: `core.BatchedSim` (reset / step / sensor messages / truth / metrics), `config`
(`ScenarioConfig`, `SCENARIOS`, `add_scenario_arguments`), `env` (PettingZoo), and the service
(`python -m services.sim`): it puts every vessel's sensor streams, the clock and truth, and hears
`usv/*/action`.

config.py     ScenarioConfig, the `simple` and `complex` scenarios, overrides
world.py      world state and physics of B worlds (kinematics, currents, obstacles, contacts, coverage)
sensors.py    nav, camera, sonar and radar rendering with the scenario's degradations
metrics.py    synergy, path efficiency (docs/metrics.md)
core.py       BatchedSim: the batched core every other part uses
env.py        PettingZoo ParallelEnv over one world
lockstep.py   the service's tick logic: action book and failsafe, injected sensor faults
recording.py  MCAP recording: our channels with JSON schemas, plus the Foxglove views (docs/recording.md)
foxglove.py   the Foxglove views in Foxglove's published protobuf schemas; local metres -> latitude/longitude
service.py    Zenoh wiring (`python -m services.sim`); `./fleet sim` is services/policy/sim_cli.py
"""
