"""The measuring: metrics, scoring, evaluation and its command, the bench and its report, the machine a run
measured, overlays and reports."""
