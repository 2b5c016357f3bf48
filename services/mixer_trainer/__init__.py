"""Centralised, offline training of the fleet's policy: shards, replay, mixers, learner, CLI.

The trainer never sits in the live loop (DESIGN §3): it reads transition shards, learns
with a QMIX/VDN/IQL mixer over per-agent Q-values and publishes policy bundles.
"""
