"""The model-based refinement: the edge model it samples, the search, the solver and the starts."""
