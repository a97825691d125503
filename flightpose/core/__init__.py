"""The small core: geometry, SO(3), cameras, tables, thread limits."""
