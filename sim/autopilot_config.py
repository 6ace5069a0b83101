"""The settings of the simulated ArduCopter (:mod:`sim.autopilot`): :class:`AutopilotConfig`.

One frozen dataclass with the command-line options (units in the names) and their
checks, the defaults they share with the command line, the MAVLink ids of the simulated
vehicle, the flight modes it flies, and the velocity and position loops fitted to
ArduCopter 4.7 SITL (``ARDUCOPTER_*``). What the options do is described in
:mod:`sim.autopilot`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.errors import UserError
from mavlink_bridge import messages as mm

SYSTEM_ID = 1
COMPONENT_ID = 1
DEFAULT_LINK = "udpout:127.0.0.1:14550"
#: Height of the microphone above the floor while the vehicle stands on the ground, m.
MIC_GROUND_HEIGHT_M = 0.10
#: Take-off altitude after arming, m.
TAKEOFF_M = 1.0
#: The flight modes the simulator flies (it arms in any of them), by number.
ARMABLE_MODES = {mode: mm.COPTER_MODES[mode]
                 for mode in (mm.COPTER_MODE_STABILIZE, mm.COPTER_MODE_GUIDED, mm.COPTER_MODE_LOITER)}
MODE_BY_NAME = {name: mode for mode, name in ARMABLE_MODES.items()}

#: ArduCopter 4.7 SITL's GUIDED answer, fitted (``python benchmarks/bench_sitl.py
#: --wind-step``, benchmarks/results/sitl-wind.md): a 3 m/s wind step with zero velocity
#: commanded pushes it 27 cm in 2.8 s and its integrator then overshoots 22 cm back; a
#: 0.3 m/s velocity step reaches 0.28 m/s after ~1.5 s. These values reproduce both
#: within a few cm (the former defaults, drag 0.4, accel 2.5, no position loop, drifted
#: 97 cm in that wind: the simulated vehicle was far from the real one).
ARDUCOPTER_DRAG_N_PER_M_S = 0.24
ARDUCOPTER_ACCEL_MAX_M_S2 = 0.74
ARDUCOPTER_VELOCITY_LOOP = {"velocity_tau_s": 0.49, "velocity_i_1_s2": 0.89,
                            "position_p_1_s": 0.44}


@dataclass(frozen=True)
class AutopilotConfig:
    """Settings of the simulated autopilot (the CLI options, units in the names).

    Attributes
    ----------
    link_url : str
        :func:`mavlink_bridge.open_link` URL.
    hover_throttle : float
        Duty the motors settle at when armed, 0-1.
    spin_up_s : float
        Time of the linear ramp from 0 to hover after arming, s.
    throttle_noise : float
        Standard deviation of the slow duty wander while armed.
    temperature_c : float
        Air temperature (SCALED_PRESSURE and the speed of sound of the audio), °C.
    wall_m : float or None
        Constant wall distance ahead of the start position, m.
    wall_profile : tuple of (t_s, distance_m) or None
        Piecewise-linear wall position over simulated time (overrides ``wall_m``).
    sample_rate_hz : int
        Audio sample rate, Hz.
    audio_out : str or None
        Path for raw int16 PCM, ``"-"`` for stdout, None for no audio.
    speed : float
        Simulated seconds per wall-clock second.
    duration_s : float or None
        Stop after this much simulated time, s.
    reboot_after_s : float or None
        Simulate a reboot at this simulated time, s.
    reboot_duration_s : float
        Silence of the link during a reboot, s.
    report_path : str or None
        JSON report written at exit.
    seed : int
        Seed of the audio and the throttle wander.
    arm_at_start : bool
        Start armed (saves a command in audio-only runs).
    prx_arming_check : bool
        Refuse arming while a proximity sensor reports no data (ArduPilot with
        ``PRX1_TYPE=2``).
    mass_kg : float
        Vehicle mass, kg.
    drag_n_per_m_s : float
        Linear drag on the air-relative velocity, N per m/s.
    accel_max_m_s2 : float
        Acceleration limit of the velocity controller (``WPNAV_ACCEL``), m/s².
    turbulence_m_s : float
        Standard deviation of the wind turbulence per horizontal axis, m/s.
    gusts : tuple of (start_s, speed_m_s, duration_s)
        Scripted gusts along +x (toward the wall).
    mic_noise : tuple of (start_s, duration_s, level_db)
        Broadband noise bursts at the microphone (wind on the mic), ``level_db``
        above the propeller sound's RMS at hover.
    mode_changes : tuple of (t_s, custom_mode)
        RC mode-switch flips.
    truth : bool
        Stream the true distance, velocity and wind as NAMED_VALUE_FLOAT.
    avoid_margin_m : float or None
        Simple avoidance margin from the forward proximity sensor, m (None = off).
    takeoff_m : float
        Altitude the vehicle takes off to once armed and spun up, m (0: stays on the ground).
    mic_ground_height_m : float
        Height of the microphone above the floor while on the ground, m.
    heights : tuple of (t_s, altitude_m)
        Scripted target altitudes (the world's; 0 lands).
    floor_reflection : float or None
        Floor reflection coefficient of the audio (0: no floor; None: the geometry's,
        0.6 by default).
    """

    link_url: str = DEFAULT_LINK
    hover_throttle: float = 0.5
    spin_up_s: float = 1.0
    throttle_noise: float = 0.005
    temperature_c: float = 20.0
    wall_m: float | None = None
    wall_profile: tuple[tuple[float, float], ...] | None = None
    sample_rate_hz: int = 44100
    audio_out: str | None = None
    speed: float = 1.0
    duration_s: float | None = None
    reboot_after_s: float | None = None
    reboot_duration_s: float = 1.0
    report_path: str | None = None
    seed: int = 0
    arm_at_start: bool = False
    prx_arming_check: bool = False
    mass_kg: float = 1.2
    drag_n_per_m_s: float = ARDUCOPTER_DRAG_N_PER_M_S
    accel_max_m_s2: float = ARDUCOPTER_ACCEL_MAX_M_S2
    turbulence_m_s: float = 0.0
    gusts: tuple[tuple[float, float, float], ...] = ()
    mic_noise: tuple[tuple[float, float, float], ...] = ()
    mode_changes: tuple[tuple[float, int], ...] = ()
    truth: bool = False
    avoid_margin_m: float | None = None
    takeoff_m: float = TAKEOFF_M
    mic_ground_height_m: float = MIC_GROUND_HEIGHT_M
    heights: tuple[tuple[float, float], ...] = ()
    floor_reflection: float | None = None

    def __post_init__(self):
        checks = {
            "hover_throttle": 0.0 < self.hover_throttle <= 1.0,
            "spin_up_s": self.spin_up_s >= 0.0,
            "throttle_noise": 0.0 <= self.throttle_noise <= 0.1,
            "temperature_c": -60.0 <= self.temperature_c <= 70.0,
            "wall_m": self.wall_m is None or 0.0 < self.wall_m <= 20.0,
            "sample_rate_hz": 8000 <= self.sample_rate_hz <= 192000,
            "speed": 0.01 <= self.speed <= 100.0,
            "duration_s": self.duration_s is None or self.duration_s > 0,
            "reboot_after_s": self.reboot_after_s is None or self.reboot_after_s >= 0,
            "reboot_duration_s": self.reboot_duration_s >= 0,
            "mass_kg": 0.05 <= self.mass_kg <= 100.0,
            "drag_n_per_m_s": 0.0 <= self.drag_n_per_m_s <= 50.0,
            "accel_max_m_s2": 0.1 <= self.accel_max_m_s2 <= 20.0,
            "turbulence_m_s": 0.0 <= self.turbulence_m_s <= 10.0,
            "avoid_margin_m": self.avoid_margin_m is None or 0.0 < self.avoid_margin_m <= 10.0,
            "takeoff_m": 0.0 <= self.takeoff_m <= 15.0,
            "mic_ground_height_m": 0.01 <= self.mic_ground_height_m <= 2.0,
            "floor_reflection": self.floor_reflection is None or -1.0 <= self.floor_reflection <= 1.0,
        }
        for key, ok in checks.items():
            # not (ok) also catches NaN, which fails every comparison
            if not ok or not _finite(getattr(self, key)):
                raise UserError(f"sim-autopilot: {key} = {getattr(self, key)!r} is out of range")
        for t_s, speed_m_s, duration_s in self.gusts:
            if not (_finite(t_s, speed_m_s, duration_s) and t_s >= 0 and duration_s > 0
                    and abs(speed_m_s) <= 30.0):
                raise UserError(f"sim-autopilot: gust {t_s:g}:{speed_m_s:g}:{duration_s:g} needs a time "
                                f">= 0 s, a speed within ±30 m/s and a duration > 0 s")
        for t_s, duration_s, level_db in self.mic_noise:
            if not (_finite(t_s, duration_s, level_db) and t_s >= 0 and duration_s > 0
                    and -40.0 <= level_db <= 40.0):
                raise UserError(f"sim-autopilot: mic noise {t_s:g}:{duration_s:g}:{level_db:g} needs a time "
                                f">= 0 s, a duration > 0 s and a level within ±40 dB")
        for t_s, altitude_m in self.heights:
            if not (_finite(t_s, altitude_m) and t_s >= 0 and 0.0 <= altitude_m <= 15.0):
                raise UserError(f"sim-autopilot: height {t_s:g}:{altitude_m:g} needs a time >= 0 s "
                                f"and an altitude in [0, 15] m")
        for t_s, mode in self.mode_changes:
            if not (_finite(t_s) and t_s >= 0):
                raise UserError(f"sim-autopilot: mode change time {t_s!r} must be >= 0 s")
            if mode not in ARMABLE_MODES:
                raise UserError(f"sim-autopilot: mode change to mode {mode!r}: the simulator has "
                                f"{', '.join(ARMABLE_MODES.values())}")
        if self.wall_profile is not None:
            times = [t for t, _ in self.wall_profile]
            if not self.wall_profile or times != sorted(times) or any(
                    not 0.0 < d <= 20.0 for _, d in self.wall_profile):
                raise UserError("sim-autopilot: wall_profile needs increasing times and "
                                "distances in (0, 20] m")


def _finite(*values) -> bool:
    return all(v is None or isinstance(v, bool) or math.isfinite(v) for v in values)


__all__ = ["AutopilotConfig", "ARMABLE_MODES", "MODE_BY_NAME", "ARDUCOPTER_DRAG_N_PER_M_S",
           "ARDUCOPTER_ACCEL_MAX_M_S2", "ARDUCOPTER_VELOCITY_LOOP", "SYSTEM_ID", "COMPONENT_ID",
           "DEFAULT_LINK", "MIC_GROUND_HEIGHT_M", "TAKEOFF_M"]
