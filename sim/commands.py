"""What the simulated autopilot does with what it receives (:mod:`sim.autopilot`):
:class:`CommandHandler`.

``COMMAND_LONG`` (arm/disarm, ``MAV_CMD_DO_SET_MODE``, ``MAV_CMD_SET_MESSAGE_INTERVAL`` /
``GET_MESSAGE_INTERVAL`` / ``REQUEST_MESSAGE``, ``MAV_CMD_DO_MOTOR_TEST``,
``MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN``; anything else is unsupported), each answered
with a ``COMMAND_ACK``; the ``SET_MODE`` message; the pilot's RC mode switch
(``--mode-change``); ``SET_POSITION_TARGET_LOCAL_NED`` (GUIDED velocity targets); and
``DISTANCE_SENSOR`` (handed to :class:`sim.sensors.DistanceSensors`). It changes the
:class:`sim.vehicle.Vehicle` and the :class:`sim.telemetry.Telemetry` rates and keeps
the record of it all for the report; the link, STATUSTEXT and reboots stay with the
autopilot, reached through the callables it is given.
"""

from __future__ import annotations

import logging
from typing import Callable

from mavlink_bridge import messages as mm
from sim.autopilot_config import ARMABLE_MODES, COMPONENT_ID, SYSTEM_ID, AutopilotConfig
from sim.clock import SimClock
from sim.sensors import DistanceSensors
from sim.telemetry import Telemetry
from sim.vehicle import N_MOTORS, Vehicle

#: The simulated autopilot's one logger (its lines read ``sim.autopilot``, whichever
#: module of it speaks).
log = logging.getLogger("sim.autopilot")

#: Longest motor test (``MAV_CMD_DO_MOTOR_TEST`` param4), s.
MOTOR_TEST_TIMEOUT_MAX_S = 600.0
#: ``MAV_CMD_COMPONENT_ARM_DISARM`` param2 that forces arming past the checks.
_ARM_FORCE_MAGIC = 21196
#: Delay of a commanded reboot after its COMMAND_ACK, s (the ACK goes out first).
REBOOT_DELAY_S = 0.05


class CommandHandler:
    """Commands, mode changes, position targets and DISTANCE_SENSOR of the simulated ArduCopter.

    Parameters
    ----------
    config : AutopilotConfig
        ``prx_arming_check`` is read.
    clock : SimClock
        Times the mode changes a command makes.
    vehicle : Vehicle
    sensors : DistanceSensors
    telemetry : Telemetry
        Its rates (``SET_MESSAGE_INTERVAL``) and messages (``REQUEST_MESSAGE``, the
        heartbeat of an RC mode switch).
    send : callable
        ``send(message)`` on the autopilot's link.
    statustext : callable
        ``statustext(severity, text)``: the autopilot's STATUSTEXT (recorded and sent).
    reboot_at : callable
        ``reboot_at(t_s)``: the autopilot reboots at simulated time ``t_s``.

    Attributes
    ----------
    commands : list of dict
        Every command and SET_MODE with its result.
    setpoints : dict
        SET_POSITION_TARGET_LOCAL_NED received: count, first and last time, ignored
        while not armed in GUIDED, without yaw rate.
    mode_changes : list of dict
        Time, mode and by whom ("command", "rc").
    guided_targets, position_targets_ignored, messages_received : int
    """

    def __init__(self, config: AutopilotConfig, clock: SimClock, vehicle: Vehicle, sensors: DistanceSensors,
                 telemetry: Telemetry, send: Callable, statustext: Callable[[int, str], None],
                 reboot_at: Callable[[float], None]):
        self.config = config
        self.clock = clock
        self.vehicle = vehicle
        self.sensors = sensors
        self.telemetry = telemetry
        self._send = send
        self._statustext = statustext
        self._reboot_at = reboot_at
        self.commands: list[dict] = []
        self.guided_targets = 0
        self.position_targets_ignored = 0
        self.setpoints = {"count": 0, "first_t_s": None, "last_t_s": None, "ignored_not_guided": 0,
                          "without_yaw_rate": 0}
        self._yaw_warning_logged = False
        self.mode_changes: list[dict] = []
        self.messages_received = 0

    def handle(self, now: float, received) -> None:
        """One received message (a :class:`mavlink_bridge.messages.Received`) at ``now``."""
        self.messages_received += 1
        msg = received.message
        sender = (received.system_id, received.component_id)
        if isinstance(msg, mm.CommandLong):
            if msg.target_system not in (0, SYSTEM_ID) or msg.target_component not in (0, COMPONENT_ID):
                return
            result = self._command(now, msg, sender)
            self.commands.append({"t_s": round(now, 4), "command": msg.command,
                                  "params": [round(p, 4) for p in msg.params], "result": result,
                                  "from": list(sender)})
            self._send(mm.CommandAck(msg.command, result, *sender))
            if msg.command == mm.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and result == mm.MAV_RESULT_ACCEPTED \
                    and int(msg.params[0]) == 1:
                self._reboot_at(now + REBOOT_DELAY_S)   # the ACK goes out first (close() flushes the queue)
        elif isinstance(msg, mm.SetMode):
            if msg.target_system not in (0, SYSTEM_ID):
                return
            result = self._set_mode(msg.base_mode, msg.custom_mode)
            self.commands.append({"t_s": round(now, 4), "command": mm.MSG_ID_SET_MODE,
                                  "params": [msg.base_mode, msg.custom_mode], "result": result,
                                  "from": list(sender)})
            self._send(mm.CommandAck(mm.MSG_ID_SET_MODE, result, *sender))
        elif isinstance(msg, mm.DistanceSensor):
            self.sensors.handle(now, msg)
        elif isinstance(msg, mm.SetPositionTargetLocalNed):
            self._position_target(now, msg)

    def _command(self, now: float, msg: mm.CommandLong, sender: tuple[int, int]) -> int:
        p = msg.params
        c = msg.command
        if c == mm.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                return self.arm(now, force=int(p[1]) == _ARM_FORCE_MAGIC)
            if p[0] == 0.0:
                if self.vehicle.armed:
                    self.vehicle.disarm(now)
                    log.info("disarmed")
                return mm.MAV_RESULT_ACCEPTED
            return mm.MAV_RESULT_FAILED
        if c == mm.MAV_CMD_DO_SET_MODE:
            return self._set_mode(int(p[0]), int(p[1]))
        if c == mm.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self.telemetry.set_interval(now, int(p[0]), p[1], sender)
        if c == mm.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p[0])
            if not self.telemetry.knows(msg_id):
                return mm.MAV_RESULT_FAILED
            self._send(self.telemetry.interval_message(msg_id))
            return mm.MAV_RESULT_ACCEPTED
        if c == mm.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0])
            if not self.telemetry.knows(msg_id):
                return mm.MAV_RESULT_FAILED
            self._send(self.telemetry.build(msg_id, now))
            return mm.MAV_RESULT_ACCEPTED
        if c == mm.MAV_CMD_DO_MOTOR_TEST:
            return self._motor_test(now, p)
        if c == mm.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if int(p[0]) == 0:
                return mm.MAV_RESULT_ACCEPTED
            if int(p[0]) != 1:
                return mm.MAV_RESULT_UNSUPPORTED
            if self.vehicle.armed:
                self._statustext(mm.MAV_SEVERITY_WARNING, "Reboot: disarm first")
                return mm.MAV_RESULT_FAILED
            return mm.MAV_RESULT_ACCEPTED
        return mm.MAV_RESULT_UNSUPPORTED

    def arm(self, now: float, force: bool = False) -> int:
        """Arm at ``now`` (``force``: past the proximity check); the command's result."""
        v = self.vehicle
        if v.armed:
            return mm.MAV_RESULT_ACCEPTED
        if v.motor_test_running(now):
            self._statustext(mm.MAV_SEVERITY_CRITICAL, "Arm: motor test running")
            return mm.MAV_RESULT_TEMPORARILY_REJECTED
        if v.mode not in ARMABLE_MODES:
            return mm.MAV_RESULT_FAILED
        if self.config.prx_arming_check and not force:
            problem = self.sensors.proximity_problem()
            if problem:
                self._statustext(mm.MAV_SEVERITY_CRITICAL, f"PreArm: {problem}")
                return mm.MAV_RESULT_FAILED
        v.arm(now)
        log.info("armed in %s", ARMABLE_MODES[v.mode])
        return mm.MAV_RESULT_ACCEPTED

    def _set_mode(self, base_mode: int, custom_mode: int) -> int:
        if not base_mode & mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mm.MAV_RESULT_UNSUPPORTED
        if custom_mode not in ARMABLE_MODES:
            self._statustext(mm.MAV_SEVERITY_WARNING, f"Flight mode change failed: mode {custom_mode}")
            return mm.MAV_RESULT_FAILED
        if custom_mode != self.vehicle.mode:
            log.info("mode %s", ARMABLE_MODES[custom_mode])
            self.mode_changes.append({"t_s": round(self.clock.now_s(), 4), "mode": ARMABLE_MODES[custom_mode],
                                      "by": "command"})
        self.vehicle.mode = custom_mode
        return mm.MAV_RESULT_ACCEPTED

    def rc_mode_switch(self, now: float, custom_mode: int) -> None:
        """``--mode-change``: the pilot flips the mode switch; a heartbeat tells at once."""
        log.info("RC mode switch: %s", ARMABLE_MODES[custom_mode])
        self.mode_changes.append({"t_s": round(now, 4), "mode": ARMABLE_MODES[custom_mode], "by": "rc"})
        self.vehicle.mode = custom_mode
        self._send(self.telemetry.heartbeat())

    def _motor_test(self, now: float, p) -> int:
        v = self.vehicle
        if v.armed:
            self._statustext(mm.MAV_SEVERITY_CRITICAL, "Motor Test: vehicle armed")
            return mm.MAV_RESULT_DENIED
        instance, throttle_type, throttle = int(p[0]), int(p[1]), float(p[2])
        timeout_s = min(max(float(p[3]), 0.0), MOTOR_TEST_TIMEOUT_MAX_S)
        count = int(p[4])
        if throttle_type == mm.MOTOR_TEST_THROTTLE_PERCENT:
            if not 0.0 <= throttle <= 100.0:
                return mm.MAV_RESULT_FAILED
            duty = throttle / 100.0
        elif throttle_type == mm.MOTOR_TEST_THROTTLE_PWM:
            if not 800.0 <= throttle <= 2200.0:
                return mm.MAV_RESULT_FAILED
            duty = min(max((throttle - 1000.0) / 1000.0, 0.0), 1.0)
        else:
            return mm.MAV_RESULT_UNSUPPORTED
        if count == 0:
            tests = ((now, now + timeout_s, tuple(range(N_MOTORS)), duty),)
            what = "all motors"
        else:
            if not 1 <= instance <= N_MOTORS:
                return mm.MAV_RESULT_FAILED
            tests = []
            for k in range(count):
                motor = instance - 1 + k
                if motor >= N_MOTORS:
                    break
                start = now + k * 1.5 * timeout_s
                tests.append((start, start + timeout_s, (motor,), duty))
            tests = tuple(tests)
            what = f"motor {instance}" + (f" and the next {len(tests) - 1}" if len(tests) > 1 else "")
        v.start_motor_test(now, tests)
        log.info("motor test: %s at duty %.2f for %.1f s", what, duty, timeout_s)
        self._statustext(mm.MAV_SEVERITY_INFO, "starting motor test")
        return mm.MAV_RESULT_ACCEPTED

    def _position_target(self, now: float, msg: mm.SetPositionTargetLocalNed) -> None:
        v = self.vehicle
        if msg.target_system not in (0, SYSTEM_ID):
            return
        sp = self.setpoints
        sp["count"] += 1
        sp["first_t_s"] = round(now, 4) if sp["first_t_s"] is None else sp["first_t_s"]
        sp["last_t_s"] = round(now, 4)
        yaw_free = mm.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mm.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
        if msg.type_mask & yaw_free == yaw_free:
            sp["without_yaw_rate"] += 1
            if not self._yaw_warning_logged:
                self._yaw_warning_logged = True
                log.warning("SET_POSITION_TARGET_LOCAL_NED ignores both yaw and yaw rate (type_mask 0x%04X): "
                            "ArduCopter would turn the nose toward the direction of travel "
                            "(WP_YAW_BEHAVIOR); send yaw rate 0 (type_mask 0x05C7) to hold the heading",
                            msg.type_mask)
        if v.mode != mm.COPTER_MODE_GUIDED or not v.armed:
            self.position_targets_ignored += 1
            sp["ignored_not_guided"] += 1
            return
        position_ignored = msg.type_mask & 0b111 == 0b111
        velocity_used = msg.type_mask & 0b111000 != 0b111000
        frames = (mm.MAV_FRAME_LOCAL_NED, mm.MAV_FRAME_LOCAL_OFFSET_NED, mm.MAV_FRAME_BODY_NED,
                  mm.MAV_FRAME_BODY_OFFSET_NED)
        if not (position_ignored and velocity_used) or msg.coordinate_frame not in frames:
            self.position_targets_ignored += 1
            log.debug("ignoring a non-velocity position target (type_mask %d)", msg.type_mask)
            return
        self.guided_targets += 1
        log.debug("GUIDED velocity target (%.3f, %.3f) m/s, frame %d", msg.vx_m_s, msg.vy_m_s,
                  msg.coordinate_frame)
        v.set_velocity_target(now, (msg.vx_m_s, msg.vy_m_s, msg.vz_m_s))


__all__ = ["CommandHandler", "MOTOR_TEST_TIMEOUT_MAX_S"]
