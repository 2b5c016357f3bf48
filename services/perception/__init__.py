"""Per-vessel perception: sync, preprocessing, tracking, frozen encoders, entity frames (DESIGN §5)."""
