"""magnav-hil: magnetometer-only orbit determination, as a hardware-in-the-loop service.

Layers (guarded by ``tests/test_layers.py``)::

    hil.physics     time & frames, gravity, atmosphere, ephemerides, SRP, forces, integrators
    hil.geomag      SHC reader, IGRF synthesis and its gradient
    hil.can         the CAN interface: magnav.dbc, codec, candump log (shared with the device)
    hil.scenario    the scenario file; hil.truth_csv the recording's truth.csv; hil.errors
    hil.estimation  sigma points, UKF, EKF, smoother, measurement models, gating
    hil.io          CAN receive, zenoh, MCAP, Rerun: adapters around the core
    hil.*           pipeline, serve, estimate, review, paper, bench, cli

The first five lines are the library layers: they import, of ``hil``, only each other, and they are
all that ``firmware_sim`` (the simulated device) may import.  Nothing in ``hil`` imports
``firmware_sim``.  ``hil.physics`` and ``hil.estimation`` import nothing from ``hil.io`` or the CLI.
"""

__version__ = "0.1.0"

from hil._jit_cache import ensure_writable_cache as _ensure_writable_cache

_ensure_writable_cache()
