"""The stream loop (acquisition and tracking) and the detector beside it."""
