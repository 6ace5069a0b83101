"""The running companion and its edges: audio sources, the MAVLink link, files, logs.

``app`` (the process's state and its loop), ``run`` (``companion run``), ``config``
(the TOML file), ``vehicle`` (what the autopilot reports), ``component`` (heartbeats,
commands, parameters, FTP), ``policy`` (what ``DISTANCE_SENSOR`` says in each state),
``audio``/``mic``/``live``/``wavio`` (audio sources and WAV files), ``record``/
``replay`` (flight logs), ``plots``. It builds on :mod:`companion.estimation`,
:mod:`companion.control` and :mod:`mavlink_bridge`; only :mod:`companion.cli` sits
above it (and alone knows the simulator).
"""
