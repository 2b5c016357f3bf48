"""Centralised, offline training of the fleet's policy: shards, replay, mixers, learner, CLI.

One job: learn per-vessel Q-networks with a QMIX/VDN/IQL mixer from transition shards and
publish policy bundles. The trainer never sits in the live loop (docs/architecture.md §3).
Public seam: `./fleet train` / `./fleet eval` (`cli.py`, `eval_cli.py`), the shard format
(`transitions.py` owns the columns; `shards.py` reads and writes them) and
`evaluation.run_episodes`, the held-out evaluation through the real perception path.
"""
