"""Shore station: the beacon link emulator, the fleet picture, a viser map and a FastAPI API (DESIGN §7)."""
