"""The simulated world: the SwissCube-like target, a numpy rasterizer, scenes and the BOP writer."""
