"""GS-MPC Workbench: Gaussian-splatting visual MPC of granular media."""

import os as _os

# OpenMP threads that spin while waiting make PyTorch 10-30x slower as soon as another process
# competes for the cores (measured: a plan took 24-77 s instead of 2.6 s on 2 loaded cores).
# Passive waiting costs nothing measurable when the machine is idle. Must be set before torch loads.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
