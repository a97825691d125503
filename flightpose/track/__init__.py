"""The track: the pose filter, its inputs and the consistency checks."""
