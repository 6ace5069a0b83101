"""Commands and parameter messages addressed to the companion, and who may send them.

:class:`CommandHandler` answers ``COMMAND_LONG`` / ``COMMAND_INT`` (wall-hold's own
``MAV_CMD_USER_1`` here, every other one through
:class:`~companion.process.component.ComponentServices`) and the parameter protocol
(through :class:`~companion.process.params.ParameterServer`), refuses senders that
``[security]`` does not allow, and saves a parameter a ground station set to the TOML
file. No clock and no link: times come in as arguments, replies go out through
``send``, texts through ``say(text, warning)``, and a changed configuration through
``apply_config(config, announce)``, which the companion spreads to its other parts.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Callable

from companion.control.engage import MAV_CMD_USER_1, WallHoldSupervisor
from companion.control.wallhold import Measurement
from companion.errors import CompanionError
from companion.process.component import ComponentServices
from companion.process.config import CompanionConfig, merge
from companion.process.params import ParameterServer
from companion.process.stats import CompanionStats
from companion.process.vehicle import VehicleState

log = logging.getLogger(__name__)


class CommandHandler:
    """See the module docstring.

    Parameters
    ----------
    config : CompanionConfig
        Replace :attr:`config` when it changes.
    vehicle : VehicleState
    hold : WallHoldSupervisor
    params : ParameterServer
    services : ComponentServices
    send, say, apply_config : callable
        See the module docstring.
    measurement : callable
        ``() -> Measurement | None``: the latest confident estimate.
    stats : CompanionStats
    config_path : path, optional
        The TOML file a ``PARAM_SET`` is saved to (None: the value holds until the
        process ends).
    """

    def __init__(self, config: CompanionConfig, vehicle: VehicleState, hold: WallHoldSupervisor,
                 params: ParameterServer, services: ComponentServices, *,
                 send: Callable[[object], None], say: Callable[[str, bool], None],
                 apply_config: Callable[[CompanionConfig, bool], None],
                 measurement: Callable[[], Measurement | None], stats: CompanionStats,
                 config_path=None):
        self.config = config
        self.vehicle = vehicle
        self.hold = hold
        self.params = params
        self.services = services
        self._send = send
        self._say = say
        self._apply_config = apply_config
        self._measurement = measurement
        self._stats = stats
        self.config_path = config_path
        sec = config.security
        #: Signing configured: commands and parameter writes must come signed.
        self._signing = bool(sec.signing_passphrase or sec.signing_key_hex)

    def for_us(self, target_system: int, target_component: int) -> bool:
        """Addressed to this component (or broadcast)."""
        return (target_system in (0, self.vehicle.own_system_id)
                and target_component in (0, self.config.identity.component_id))

    def on_command(self, rx, now_s: float) -> None:
        """``COMMAND_LONG`` or ``COMMAND_INT`` ``rx`` (a received frame) at ``now_s``."""
        from mavlink_bridge import messages as m

        cmd = rx.message
        if not self.for_us(cmd.target_system, cmd.target_component):
            return
        if cmd.command != MAV_CMD_USER_1:
            answer = self.services.command(rx, self.vehicle.own_system_id)
            for message in answer.messages:
                self._send(message)
            if answer.messages:
                self._stats.commands_answered += 1
                log.log(logging.INFO if answer.handled else logging.DEBUG,
                        "command %d from %d/%d: result %d", cmd.command, rx.system_id,
                        rx.component_id, answer.messages[0].result)
            return
        params = cmd.all_params if isinstance(cmd, m.CommandInt) else cmd.params
        refusal = self.refusal(rx, "MAV_CMD_USER_1")
        if refusal is not None:
            self._send(m.CommandAck(command=cmd.command, result=m.MAV_RESULT_DENIED,
                                    target_system=rx.system_id, target_component=rx.component_id))
            self._say(refusal, True)
            return
        measurement = self._measurement()
        fresh = measurement is not None and \
            now_s - measurement.t_s <= self.config.wallhold.lost_timeout_s
        reply = self.hold.on_user_command(params, now_s, self.vehicle, fresh)
        self._send(m.CommandAck(command=cmd.command, result=reply.result,
                                target_system=rx.system_id, target_component=rx.component_id))
        self._stats.commands_answered += 1
        log.info("MAV_CMD_USER_1 %s from %d/%d: result %d", params[:2], rx.system_id,
                 rx.component_id, reply.result)
        self._say(reply.text, reply.warning)
        if reply.result == m.MAV_RESULT_ACCEPTED:
            # The set distance is a parameter too: tell the ground stations.
            distance = self.hold.controller.distance_m
            if abs(distance - self.config.wallhold.distance_m) > 1e-6:
                self._apply_config(merge(self.config, {"wallhold": {"distance_m": distance}}),
                                   True)

    def refusal(self, rx, what: str) -> str | None:
        """Why a command or parameter write from ``rx``'s sender is refused, or None.

        Allowed: the autopilot of our vehicle and the ground stations of
        ``security.gcs_system_ids``; with signing configured, only signed frames (a
        frame with a wrong signature never gets here: the link drops it).
        """
        sec = self.config.security
        autopilot = (rx.system_id == self.vehicle.system_id
                     and rx.component_id == self.vehicle.component_id)
        if not autopilot and rx.system_id not in sec.gcs_system_ids:
            log.warning("%s from system %d component %d refused: not an allowed ground "
                        "station (security.gcs_system_ids %s)", what, rx.system_id,
                        rx.component_id, list(sec.gcs_system_ids))
            # "sysid", not "system": the reason must fit one STATUSTEXT with "ACW: ".
            return f"{what} refused: sysid {rx.system_id} not allowed"
        if self._signing and not rx.signed:
            log.warning("%s from system %d component %d refused: not signed", what,
                        rx.system_id, rx.component_id)
            return f"{what} refused: not signed"
        return None

    def on_param(self, rx) -> None:
        """``PARAM_REQUEST_LIST``, ``PARAM_REQUEST_READ`` or ``PARAM_SET`` ``rx``."""
        from mavlink_bridge import messages as m

        msg = rx.message
        if isinstance(msg, m.ParamSet) and self.for_us(msg.target_system, msg.target_component):
            refusal = self.refusal(rx, f"PARAM_SET {msg.param_id}")
            if refusal is not None:
                # As for a refused value: the unchanged value, so the GCS sees it did not take.
                try:
                    self._send(self.params.value_message(msg.param_id))
                except KeyError:
                    pass
                # The parameter's name says it is a write: "PARAM_SET " would push the
                # reason past the 50 characters of a STATUSTEXT.
                self._say(refusal.removeprefix("PARAM_SET ")[:45], True)
                return
        result = self.params.handle(msg)
        for reply in result.replies:
            self._send(reply)
        if result.error:
            log.warning("%s", result.error)
            if result.status is not None:
                # With the "ACW: " every other STATUSTEXT of the companion has.
                self._send(replace(result.status, text=f"ACW: {result.status.text}"[:50]))
                self._stats.statustexts_sent += 1
        if result.config is not None:
            self._stats.params_set += 1
            self._apply_config(result.config, False)
            log.info("parameter set by %d/%d: %s", rx.system_id, rx.component_id, result.changed)
            self._persist(result.changed)

    def _persist(self, changed: dict) -> None:
        if self.config_path is None:
            log.info("parameter not saved: no configuration file (--config)")
            return
        from companion.process.params import persist
        try:
            persist(self.config_path, changed)
        except CompanionError as exc:
            log.error("parameter not saved: %s", exc)
            self._say("parameter not saved to the config file", True)
