"""The small core: geometry, SO(3), intrinsics and cameras, the estimator's status, tables, thread limits."""
