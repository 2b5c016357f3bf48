"""The fleet's services: sim, perception, policy, mixer_trainer, shore_station, and the fleet CLI."""
