"""Pure estimation: spectra, physics, the free-field table, calibration, the estimator.

Array code only: no I/O, no clock, no sockets, no threads. It may import
:mod:`companion.errors` and numpy/scipy, nothing else of the project
(``tests/test_layers.py`` checks it). A line that reads a file, a socket or the time
belongs in :mod:`companion.process`.
"""
