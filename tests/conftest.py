"""The suite's process settings.

One torch thread in every test process: the tests' models are tiny (64² inputs, 16 channels), so a
second intra-op thread buys nothing idle, and on a loaded machine torch's threads wait on each other at
every operator (a training fixture went from 5 s idle to over 2 min with two threads beside two busy
processes, 13 s with one). The suite runs its test files in parallel processes instead (README:
``pytest -n auto``). Training tests that set ``threads`` in their config set it to 1 for the same reason.
"""

try:
    import torch
except ImportError:  # the runtime image: the torch tests skip themselves
    torch = None

if torch is not None:
    torch.set_num_threads(1)
