"""Per-vessel policy: Tactical Relational Graph, Graph-Gated Transformer, Q-head, bundles, decisions (docs/architecture.md §6).

One job: turn one vessel's entity frame into its motion primitive (and its beacon/status frames).
Public seam: `decide.Decider` (frame → `Action`, with failsafe, shore commands and safety shield),
`bundle.Registry` (versioned policy bundles in `models/`), `baselines.make_policy` (classical
planners), `onboard.OnboardReporter` (the vessel side of the shore link), and the service
(`python -m services.policy --usv I`): it hears `usv/<I>/entities` and `shore/cmd/<I>`, puts
`usv/<I>/action`, `usv/<I>/beacon`, `usv/<I>/status`. `sim_cli.py` is `./fleet sim`; `explain.py` is
`./fleet explain` (a recorded decision re-run and drawn).
"""
