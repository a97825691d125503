"""flightpose: wide-depth-range 6D pose estimation of a spacecraft, onboard runtime.

This package is the flight side. It never imports torch, ``export`` or ``sim_link``
(``flightpose.cli`` aside, which dispatches to them lazily).
"""

__version__ = "0.1.0"
