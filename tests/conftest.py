"""The suite's process settings.

One torch thread in every test process: the tests' models are tiny (64² inputs, 16 channels), so a
second intra-op thread buys nothing idle, and on a loaded machine torch's threads wait on each other at
every operator (the pipeline tests' training fixture, 5 s on an idle machine: 132 s with two threads and 13 s
with one beside other work, 192 s and 74 s with two busy loops as well). The suite runs its tests in parallel
processes instead (README: ``pytest -n auto``). Training tests that set ``threads`` in their config set it
to 1 for the same reason.
"""

try:
    import torch
except ImportError:  # the runtime image: the torch tests skip themselves
    torch = None

if torch is not None:
    torch.set_num_threads(1)
