"""The wire: the frame protocol, its codec and pixels, pose messages, telemetry, authentication."""
