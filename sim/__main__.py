"""``python -m sim``: the simulated autopilot (see :mod:`sim.autopilot`)."""

from sim.autopilot import main

raise SystemExit(main())
