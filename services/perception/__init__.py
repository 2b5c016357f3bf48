"""Per-vessel perception: sync, preprocessing, tracking, frozen encoders, entity frames (docs/architecture.md §5).

One job: turn one vessel's own sensor streams into one entity frame per decision.
Public seam: `pipeline.PerceptionPipeline` (one vessel: `step(t_s, messages) -> EntityFrame`) and `BatchedPerception`,
the encoder bundle (`encoders.py`, `./fleet perception pretrain`), and the service
(`python -m services.perception --usv I`): it hears `fleet/<run>/sim/usv/<I>/*` and puts
`fleet/<run>/usv/<I>/entities`.
"""
