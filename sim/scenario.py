"""Closed-loop wall-hold scenarios and their metrics (pure: no I/O, no processes).

A :class:`Scenario` is a timeline in the simulated autopilot's time (its
``time_boot_ms``): what the ground station does (arm, GUIDED, ``MAV_CMD_USER_1``) and
what the world does (the start distance, turbulence, gusts, a noise burst at the
microphone, the pilot flipping the mode switch, the pilot changing the height). The
vehicle starts on the ground and, once armed, takes off to ``takeoff_m`` (1 m) in
about 5 s, so wall-hold is engaged 6 s after arming, once it is up. :mod:`sim.session`
plays it against the simulated autopilot and the companion; :func:`metrics` scores
the log it records.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Action:
    """One timed event. ``kind`` is one of

    ``"mode"`` (the ground station sets ``value``, e.g. ``"GUIDED"``), ``"arm"``,
    ``"engage"`` (``MAV_CMD_USER_1`` on at ``value`` m), ``"set"`` (a new set distance,
    m), ``"disengage"``, ``"gust"`` (``value`` m/s toward the wall for ``duration_s``),
    ``"mic_noise"`` (a noise burst at the microphone for ``duration_s``, ``value`` dB
    above the propeller noise: the estimate is lost; +10 dB does not clip),
    ``"pilot_mode"`` (the pilot's RC switch to mode ``value``), ``"height"`` (the pilot
    flies at ``value`` m above the ground from then on; the companion never changes the
    height).
    """

    t_s: float
    kind: str
    value: float | str | None = None
    duration_s: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """A closed-loop run: start distance, turbulence, timeline, length, take-off altitude."""

    name: str
    description: str
    start_distance_m: float
    duration_s: float
    turbulence_m_s: float
    actions: tuple[Action, ...] = field(default_factory=tuple)
    takeoff_m: float = 1.0

    def of_kind(self, kind: str) -> list[Action]:
        return [a for a in self.actions if a.kind == kind]

    def sim_args(self) -> list[str]:
        """``python -m sim`` options for the world's part of the timeline."""
        args = ["--wall-m", f"{self.start_distance_m:g}",
                "--turbulence-m-s", f"{self.turbulence_m_s:g}"]
        gusts = [f"{a.t_s:g}:{a.value:g}:{a.duration_s:g}" for a in self.of_kind("gust")]
        noise = [f"{a.t_s:g}:{a.duration_s:g}" + ("" if a.value is None else f":{a.value:g}")
                 for a in self.of_kind("mic_noise")]
        modes = [f"{a.t_s:g}:{a.value}" for a in self.of_kind("pilot_mode")]
        heights = [f"{a.t_s:g}:{a.value:g}" for a in self.of_kind("height")]
        args += ["--takeoff-m", f"{self.takeoff_m:g}"]
        if heights:
            args += ["--height", ",".join(heights)]
        if gusts:
            args += ["--gust", ",".join(gusts)]
        if noise:
            args += ["--mic-noise", ",".join(noise)]
        if modes:
            args += ["--mode-change", ",".join(modes)]
        return args

    def ground_actions(self) -> list[Action]:
        """What the ground station does, in time order."""
        return sorted((a for a in self.actions if a.kind in ("mode", "arm", "engage", "set",
                                                              "disengage")),
                      key=lambda a: a.t_s)


#: Every scenario's events after the take-off come this much later than before the
#: vehicle had to take off (arming at 1 s, airborne from 2 s, at 1 m from ~6 s).
TAKEOFF_DELAY_S = 3.0
_D = TAKEOFF_DELAY_S

SCENARIOS: dict[str, Scenario] = {
    "tour": Scenario(
        name="tour",
        description="take off to 1 m, start at 0.8 m, hold 0.4 m, step to 0.3 m, down to 0.5 m, "
                    "a 3 m/s wind toward the wall for 3 s, a lost-estimate episode, back up to 1 m, "
                    "the pilot leaves GUIDED",
        start_distance_m=0.8, duration_s=38.0 + _D, turbulence_m_s=0.03,
        actions=(Action(0.5, "mode", "GUIDED"), Action(1.0, "arm"),
                 Action(4.0 + _D, "engage", 0.4), Action(11.0 + _D, "set", 0.3),
                 Action(13.0 + _D, "height", 0.5),
                 # The burst 6 s after the gust has stopped (5 s in "bench"): ArduCopter's
                 # rebound when a gust stops (fitted in sim/) still moved the vehicle
                 # 1-2.4 cm 4 s after it, which is not what the held-on-odometry figure
                 # is about.
                 Action(17.0 + _D, "gust", 3.0, 3.0), Action(26.0 + _D, "mic_noise", 10.0, 4.0),
                 Action(31.0 + _D, "height", 1.0),
                 Action(35.0 + _D, "pilot_mode", "LOITER"))),
    "bench": Scenario(
        name="bench",
        description="the issue's targets: step 0.6 -> 0.35 m, 20 s of hold in turbulence, "
                    "a 3 m/s wind for 3 s (as on ArduCopter SITL), a lost estimate, a mode change "
                    "(at 1 m above the floor)",
        start_distance_m=0.6, duration_s=60.0 + _D, turbulence_m_s=0.05,
        actions=(Action(0.5, "mode", "GUIDED"), Action(1.0, "arm"),
                 Action(4.0 + _D, "engage", 0.6), Action(9.0 + _D, "set", 0.35),
                 Action(34.0 + _D, "gust", 3.0, 3.0), Action(42.0 + _D, "mic_noise", 10.0, 4.0),
                 Action(56.0 + _D, "pilot_mode", "LOITER"))),
    "hold": Scenario(
        name="hold", description="hold 0.4 m for 30 s in turbulence (at 1 m above the floor)",
        start_distance_m=0.4, duration_s=36.0 + _D, turbulence_m_s=0.05,
        actions=(Action(0.5, "mode", "GUIDED"), Action(1.0, "arm"),
                 Action(4.0 + _D, "engage", 0.4))),
}

#: Windows and tolerances of the targets (issue #4).
STEP_FROM_M, STEP_TO_M = 0.6, 0.35
STEP_BAND_M = 0.02
HOLD_WINDOW_S = 20.0
#: The wall-hold targets (issue #4), one home for the report and the benchmark: the step
#: settles within STEP_BAND_M in this long, overshoots at most this, the hold's RMS
#: error in turbulence, the closest the 3 m/s gust may push, the setpoint rate.
STEP_SETTLE_MAX_S = 3.0
STEP_OVERSHOOT_MAX_M = 0.03
HOLD_RMS_MAX_M = 0.01
GUST_MIN_M = 0.15
SETPOINT_RATE_MIN_HZ = 10.0
#: While the estimate is lost the hold goes on on odometry: within this of the set distance.
LOST_HOLD_M = 0.02
#: The floor detection rate counts the times the vehicle is this far above the ground, m.
FLOOR_AIRBORNE_M = 0.2
#: A floor reading older than this no longer counts as the reading of a slot, s.
FLOOR_READING_MAX_AGE_S = 0.15


def lost_limits(wallhold) -> tuple[float, float]:
    """(zero velocity after, setpoints stopped after) limits of a lost estimate, s, for
    a ``WallHoldConfig``: the hold goes on on odometry up to ``coast_s`` after the last
    estimate (else braking starts after ``lost_timeout_s``), then zero velocity within
    0.2 s, for ``brake_s``, then the setpoints stop within one period."""
    held_s = max(wallhold.coast_s, wallhold.lost_timeout_s)
    return held_s + 0.2, held_s + wallhold.brake_s + 1.0 / wallhold.rate_hz


@dataclass(frozen=True)
class Metrics:
    """Scores of one run (None where the scenario has no such part), SI units."""

    step_settle_s: float | None = None
    step_overshoot_m: float | None = None
    hold_rms_m: float | None = None
    gust_min_distance_m: float | None = None
    lost_zero_after_s: float | None = None
    lost_stop_after_s: float | None = None
    lost_hold_error_m: float | None = None
    setpoints_after_mode_change: int | None = None
    min_distance_m: float | None = None
    setpoint_rate_hz: float | None = None
    floor_median_abs_error_m: float | None = None
    floor_detection_rate: float | None = None

    def rows(self, lost_stop_limit_s: float, lost_zero_limit_s: float = 0.5
             ) -> list[tuple[str, str, str, bool | None]]:
        """(target, measured, limit, met) for the report; the limits of a lost estimate
        follow the run's configuration (:func:`lost_limits`)."""
        def f(v, unit, scale=1.0, digits=2):
            return "-" if v is None else f"{v * scale:.{digits}f} {unit}"
        out = [
            ("step 0.6 -> 0.35 m: within ±2 cm after", f(self.step_settle_s, "s"),
             f"<= {STEP_SETTLE_MAX_S:g} s",
             None if self.step_settle_s is None else self.step_settle_s <= STEP_SETTLE_MAX_S),
            ("step overshoot", f(self.step_overshoot_m, "cm", 100, 1),
             f"<= {STEP_OVERSHOOT_MAX_M * 100:g} cm",
             None if self.step_overshoot_m is None else self.step_overshoot_m <= STEP_OVERSHOOT_MAX_M),
            (f"hold: RMS distance error over {HOLD_WINDOW_S:g} s in turbulence",
             f(self.hold_rms_m, "cm", 100, 2), f"<= {HOLD_RMS_MAX_M * 100:g} cm",
             None if self.hold_rms_m is None else self.hold_rms_m <= HOLD_RMS_MAX_M),
            ("3 m/s wind toward the wall for 3 s: closest distance",
             f(self.gust_min_distance_m, "m", 1, 3), f">= {GUST_MIN_M:g} m",
             None if self.gust_min_distance_m is None else self.gust_min_distance_m >= GUST_MIN_M),
            ("estimate lost: held on odometry within ±2 cm (worst error)",
             f(self.lost_hold_error_m, "cm", 100, 1), "<= 2 cm",
             None if self.lost_hold_error_m is None else self.lost_hold_error_m <= LOST_HOLD_M),
            ("estimate lost: zero velocity commanded after", f(self.lost_zero_after_s, "s"),
             f"<= {lost_zero_limit_s:.2f} s",
             None if self.lost_zero_after_s is None else self.lost_zero_after_s <= lost_zero_limit_s),
            ("estimate lost: setpoints stopped after", f(self.lost_stop_after_s, "s"),
             f"<= {lost_stop_limit_s:.2f} s",
             None if self.lost_stop_after_s is None else self.lost_stop_after_s <= lost_stop_limit_s),
            ("mode change: setpoints after the companion saw it",
             "-" if self.setpoints_after_mode_change is None else str(self.setpoints_after_mode_change),
             "0", None if self.setpoints_after_mode_change is None
             else self.setpoints_after_mode_change == 0),
            ("setpoint rate while holding", f(self.setpoint_rate_hz, "Hz", 1, 1),
             f">= {SETPOINT_RATE_MIN_HZ:g} Hz",
             None if self.setpoint_rate_hz is None else self.setpoint_rate_hz >= SETPOINT_RATE_MIN_HZ),
            # The floor (the companion's ACW_FLOOR estimates): measured, no target yet.
            ("floor: median |reading - true height|", f(self.floor_median_abs_error_m, "cm", 100, 1),
             "-", None),
            (f"floor: slots with a reading while above {FLOOR_AIRBORNE_M:g} m",
             f(self.floor_detection_rate, "%", 100, 0), "-", None),
        ]
        return out


def metrics(scenario: Scenario, truth: np.ndarray, setpoints: np.ndarray, events: list,
            *, estimates: np.ndarray | None = None, heights: np.ndarray | None = None,
            floor: np.ndarray | None = None, ground_height_m: float = 0.10) -> Metrics:
    """Score a run.

    Parameters
    ----------
    scenario : Scenario
    truth : ndarray, shape (n, 2)
        (t_s, true microphone-to-wall distance m), in time order.
    setpoints : ndarray, shape (k, 2)
        (t_s, commanded velocity toward the wall m/s) of every setpoint the
        companion sent.
    events : list of (t_s, kind, detail)
        ``"ack"`` (detail: the action it answers, e.g. ``"set 0.35"``), ``"mode_seen"``
        (the autopilot's heartbeat with a new mode passed on to the companion),
        ``"statustext"`` (detail: the text).
    estimates : ndarray, shape (m, 2), optional
        (t_s, confident estimate m): the last one before a noise burst is when the
        estimate was lost.
    heights : ndarray, shape (h, 2), optional
        (t_s, true height of the microphone above the floor m), in time order.
    floor : ndarray, shape (r, 2), optional
        (t_s, floor distance m) of every floor estimate the companion sent
        (``ACW_FLOOR``), NaN for none. The floor metrics (:func:`floor_metrics`) are None
        without any.
    ground_height_m : float
        The microphone's height above the floor on the ground, m.
    """
    t, d = truth[:, 0], truth[:, 1]
    out: dict = {}
    if t.size:
        out["min_distance_m"] = float(np.min(d))
    ack_t = {detail: ts for ts, kind, detail in events if kind == "ack"}
    # Step: from the "set 0.35" of a scenario that held 0.6 before it.
    step = [a for a in scenario.of_kind("set") if math.isclose(float(a.value), STEP_TO_M)]
    if step and any(math.isclose(float(a.value), STEP_FROM_M) for a in scenario.of_kind("engage")):
        t0 = ack_t.get(f"set {STEP_TO_M:g}", step[0].t_s)
        end = _next_world_event(scenario, t0)
        sel = (t >= t0) & (t <= end)
        if np.any(sel):
            outside = np.flatnonzero(np.abs(d[sel] - STEP_TO_M) > STEP_BAND_M)
            ts = t[sel]
            out["step_settle_s"] = float(ts[outside[-1]] - t0) if outside.size else 0.0
            if outside.size and outside[-1] == ts.size - 1:
                out["step_settle_s"] = math.inf          # never settled
            out["step_overshoot_m"] = float(max(0.0, STEP_TO_M - np.min(d[sel])))
            # Hold: the 20 s after settling (+1 s), before the next world event.
            h0 = t0 + (out["step_settle_s"] if math.isfinite(out["step_settle_s"]) else 0.0) + 1.0
            hsel = (t >= h0) & (t <= min(h0 + HOLD_WINDOW_S, end))
            if np.count_nonzero(hsel) > 10 and t[hsel][-1] - t[hsel][0] >= HOLD_WINDOW_S - 1.0:
                out["hold_rms_m"] = float(np.sqrt(np.mean((d[hsel] - STEP_TO_M) ** 2)))
    if "hold_rms_m" not in out and scenario.name == "hold":
        engage = scenario.of_kind("engage")[0]
        h0 = ack_t.get(f"engage {float(engage.value):g}", engage.t_s) + 5.0
        hsel = (t >= h0) & (t <= h0 + HOLD_WINDOW_S)
        if np.count_nonzero(hsel) > 10:
            out["hold_rms_m"] = float(np.sqrt(np.mean((d[hsel] - float(engage.value)) ** 2)))
    for gust in scenario.of_kind("gust"):
        sel = (t >= gust.t_s) & (t <= gust.t_s + gust.duration_s + 4.0)
        if np.any(sel):
            m = float(np.min(d[sel]))
            out["gust_min_distance_m"] = min(out.get("gust_min_distance_m", math.inf), m)
    sp_t = setpoints[:, 0] if setpoints.size else np.zeros(0)
    sp_v = setpoints[:, 1] if setpoints.size else np.zeros(0)
    for burst in scenario.of_kind("mic_noise"):
        lost_t = burst.t_s
        if estimates is not None and estimates.size:
            before = estimates[estimates[:, 0] <= burst.t_s + 0.5, 0]
            after_start = before[before >= burst.t_s - 1.0]
            if after_start.size:
                lost_t = float(after_start[-1])
        window = (sp_t > lost_t) & (sp_t <= burst.t_s + burst.duration_s)
        zero = np.flatnonzero(window & (sp_v == 0.0))
        if zero.size:
            out["lost_zero_after_s"] = float(sp_t[zero[0]] - lost_t)
            # The set distance then: the one of the last "set" / "engage" before.
            held = [a for a in scenario.actions if a.kind in ("engage", "set")
                    and a.t_s <= burst.t_s]
            sel = (t >= lost_t) & (t <= sp_t[zero[0]])
            if held and np.any(sel):
                out["lost_hold_error_m"] = float(np.max(np.abs(d[sel] - float(held[-1].value))))
        sent = np.flatnonzero(window)
        if sent.size:
            out["lost_stop_after_s"] = float(sp_t[sent[-1]] - lost_t)
    pilot = scenario.of_kind("pilot_mode")
    if pilot:
        seen = [ts for ts, kind, detail in events if kind == "mode_seen" and ts >= pilot[0].t_s - 0.5]
        if seen:
            # A setpoint already on its way when the heartbeat arrived is not "after".
            out["setpoints_after_mode_change"] = int(np.count_nonzero(sp_t > seen[0] + 0.05))
    engage = scenario.of_kind("engage")
    if engage and sp_t.size > 20:
        t_engage = ack_t.get(f"engage {float(engage[0].value):g}", engage[0].t_s)
        first_world = min([a.t_s for a in scenario.actions if a.kind in ("gust", "mic_noise",
                                                                          "pilot_mode")]
                          + [scenario.duration_s])
        sel = (sp_t >= t_engage + 1.0) & (sp_t <= first_world)
        if np.count_nonzero(sel) > 2:
            span = sp_t[sel][-1] - sp_t[sel][0]
            if span > 0:
                out["setpoint_rate_hz"] = float((np.count_nonzero(sel) - 1) / span)
    if heights is not None and floor is not None:
        out.update(floor_metrics(heights, floor, ground_height_m))
    return Metrics(**out)


def floor_metrics(heights: np.ndarray, floor: np.ndarray, ground_height_m: float = 0.10) -> dict:
    """Scores of the companion's downward (floor) readings.

    ``floor_median_abs_error_m``: the median over the in-range readings of
    ``|reading - true height|``, the true height interpolated at each reading's time.
    ``floor_detection_rate``: over the truth samples (20 Hz slots) at which the vehicle
    is more than :data:`FLOOR_AIRBORNE_M` above the ground (true height minus
    ``ground_height_m``), the fraction whose latest floor message, no older than
    :data:`FLOOR_READING_MAX_AGE_S`, is an in-range reading. Both are None without any
    floor message; the error is None without an in-range reading, the rate without a
    slot in the air.

    Parameters
    ----------
    heights : ndarray, shape (h, 2)
        (t_s, true microphone height above the floor m), in time order.
    floor : ndarray, shape (r, 2)
        (t_s, reading m or NaN), in time order.
    ground_height_m : float

    Returns
    -------
    dict
        ``floor_median_abs_error_m`` and ``floor_detection_rate``.
    """
    out = {"floor_median_abs_error_m": None, "floor_detection_rate": None}
    heights = np.asarray(heights, dtype=float).reshape(-1, 2)
    floor = np.asarray(floor, dtype=float).reshape(-1, 2)
    if floor.shape[0] == 0 or heights.shape[0] == 0:
        return out
    ok = np.isfinite(floor[:, 1])
    if np.any(ok):
        true_at = np.interp(floor[ok, 0], heights[:, 0], heights[:, 1])
        out["floor_median_abs_error_m"] = float(np.median(np.abs(floor[ok, 1] - true_at)))
    t, h = heights[:, 0], heights[:, 1]
    airborne = (h - ground_height_m) > FLOOR_AIRBORNE_M
    if np.any(airborne):
        idx = np.searchsorted(floor[:, 0], t[airborne], side="right") - 1
        have = idx >= 0
        j = np.maximum(idx, 0)
        fresh = have & (t[airborne] - floor[j, 0] <= FLOOR_READING_MAX_AGE_S) & np.isfinite(floor[j, 1])
        out["floor_detection_rate"] = float(np.mean(fresh))
    return out


def _next_world_event(scenario: Scenario, after_s: float) -> float:
    times = [a.t_s for a in scenario.actions if a.t_s > after_s and a.kind in
             ("gust", "mic_noise", "pilot_mode", "set", "engage", "disengage")]
    return min(times + [scenario.duration_s])
