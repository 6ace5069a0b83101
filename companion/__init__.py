"""Acoustic wall-distance sensing from a vehicle's own propeller noise.

Three layers, one folder each, with the arrows pointing down:

- :mod:`companion.estimation`: spectra, physics, the free-field table, calibration and
  the estimator (pure array code: no I/O, no clock);
- :mod:`companion.control`: the wall-hold controller and its engage state machine (pure);
- :mod:`companion.process`: the running process and its edges (audio, MAVLink link,
  files, config, logs).

:mod:`companion.errors` is the one exception hierarchy; the command line is
:mod:`companion.cli` (``companion --help``), the only module that also knows the
simulator (``sim``).
"""

__version__ = "0.1.0"
