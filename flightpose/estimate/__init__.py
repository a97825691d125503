"""The estimate: the artifact, the network session, level fusion, quotas, detection, the single-frame pipeline
and its fovea pass."""
