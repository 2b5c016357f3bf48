"""The fleet's services, floor by floor: transport, sim, perception, policy, shore_station, mixer_trainer, fleet (docs/architecture.md §10)."""
