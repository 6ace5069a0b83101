"""Acoustic wall-distance sensing from a vehicle's own propeller noise.

The estimator and the calibration table are pure array code (no I/O, no clock):
:mod:`companion.estimator`, :mod:`companion.table`, :mod:`companion.calibrate`.
The command line is :mod:`companion.cli` (``companion --help``).
"""

__version__ = "0.1.0"
