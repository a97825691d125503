"""The measuring: metrics, scoring, evaluation, the bench, overlays and reports."""
