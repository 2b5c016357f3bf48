"""Per-vessel policy: Tactical Relational Graph, Graph-Gated Transformer, Q-head, bundles, decisions (DESIGN §6)."""
