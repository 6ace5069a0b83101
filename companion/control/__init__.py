"""Pure control: the wall-hold controller and the engage/disengage state machine.

It takes measurements and the vehicle's state as values and returns setpoints; the
clock comes in as an argument. It may import :mod:`companion.estimation`,
:mod:`companion.errors` and the MAVLink constants of :mod:`mavlink_bridge.messages`,
never :mod:`companion.process` (``tests/test_layers.py`` checks it).
"""
