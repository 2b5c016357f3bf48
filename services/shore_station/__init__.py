"""Shore station: the beacon link emulator, the fleet picture, a viser map and a FastAPI API (docs/architecture.md §7).

One job: show the operator the fleet as the shore would see it, through an emulated thin radio link.
Public seam: `link.LinkBank` (the emulator; `link_events` reads `protocol.faults` files),
`picture.FleetPicture` (beacons in, vessel views and coverage estimate out), `station.Station`,
the HTTP API (`api.py`, OpenAPI at /docs), the map (`map.py`) and the replay (`replay.py`: a
recording fed to the same station, map and API, no Zenoh); the service hears every
vessel's `beacon`/`status`, the sim's clock and truth, and puts `shore/cmd/<i>`.
"""
