"""The pieces of the companion loop, each alone: the audio intake, the publisher and the
command handler (``companion/process/{intake,publisher,commands}.py``).

No link, no clock, no thread: each piece is given its inputs and times as values and
what it says and sends is collected in lists. The whole loop over real sockets is in
``tests/test_companion_run.py`` and ``tests/test_faults.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.control.engage import MAV_CMD_USER_1, WallHoldSupervisor
from companion.errors import AudioError, AudioLostError
from companion.estimation.estimator import Estimate
from companion.process.commands import CommandHandler
from companion.process.component import ComponentServices
from companion.process.config import CompanionConfig, merge
from companion.process.intake import (AUDIO_RETRY_S, AUDIO_STALL_S, AUDIO_START_S, UNUSABLE_REPORT_S,
                                      AudioIntake)
from companion.process.params import ParameterServer
from companion.process.policy import SensorState
from companion.process.publisher import Publisher
from companion.process.stats import CompanionStats
from companion.process.vehicle import VehicleState
from mavlink_bridge import messages as m


class Said(list):
    """Collects ``say(text, warning)``."""

    def __call__(self, text, warning=False):
        self.append((text, warning))

    def texts(self):
        return [t for t, _ in self]


class Table:
    def check_audio(self, sample_rate_hz):
        if sample_rate_hz != 44100:
            raise AssertionError("the intake must check a reopened source's rate")


class Source:
    """An audio source whose next answers are scripted: an array, or an exception."""

    sample_rate_hz = 44100

    def __init__(self, answers):
        self.answers = list(answers)
        self.closed = False

    def read(self, n_frames, timeout_s=None):
        answer = self.answers.pop(0) if self.answers else np.zeros(0, np.float32)
        if isinstance(answer, Exception):
            raise answer
        return answer

    def close(self):
        self.closed = True


BLOCK = np.full(512, 0.1, dtype=np.float32)
EMPTY = np.zeros(0, dtype=np.float32)


def intake(source, reopen=None):
    said, events = Said(), []
    piece = AudioIntake(source, Table(), start_s=0.0, reopen=reopen, say=said,
                        on_lost=lambda: events.append("lost"), on_gap=lambda: events.append("gap"),
                        stats=CompanionStats(), real_time=False)
    return piece, said, events


# --------------------------------------------------------------------------- intake
def test_intake_says_a_stall_once_and_the_audio_back_when_samples_flow():
    piece, said, _ = intake(Source([BLOCK, EMPTY, EMPTY, EMPTY, BLOCK]))
    assert piece.read(0.0, 512, 0.1).size == 512 and piece.fault is None
    assert piece.read(AUDIO_STALL_S * 0.5, 512, 0.1).size == 0 and piece.fault is None
    piece.read(AUDIO_STALL_S + 0.1, 512, 0.1)
    piece.read(AUDIO_STALL_S + 0.2, 512, 0.1)
    assert piece.fault == "audio stalled"
    assert said == [("audio stalled: no samples", True)]
    assert piece.read(AUDIO_STALL_S + 0.3, 512, 0.1).size == 512
    assert piece.fault is None and said[-1] == ("audio back", False)


def test_intake_gives_a_source_its_start_up_time_before_calling_it_stalled():
    piece, said, _ = intake(Source([EMPTY] * 3 + [BLOCK, EMPTY, EMPTY]))
    assert piece.read(AUDIO_STALL_S + 0.1, 512, 0.1).size == 0
    assert piece.fault is None and piece.starting and said == []
    assert piece.read(AUDIO_START_S - 0.1, 512, 0.1).size == 0 and piece.fault is None
    piece.read(AUDIO_START_S + 0.1, 512, 0.1)
    assert piece.fault == "audio stalled" and not piece.starting
    assert said == [(f"audio stalled: no samples in the first {AUDIO_START_S:g} s", True)]
    # The first samples: measuring; from now on a stall is AUDIO_STALL_S.
    t0 = AUDIO_START_S + 0.2
    assert piece.read(t0, 512, 0.1).size == 512
    assert piece.fault is None and not piece.starting and said[-1] == ("audio back", False)
    piece.read(t0 + AUDIO_STALL_S * 0.5, 512, 0.1)
    assert piece.fault is None
    piece.read(t0 + AUDIO_STALL_S + 0.1, 512, 0.1)
    assert piece.fault == "audio stalled" and said[-1] == ("audio stalled: no samples", True)


def test_intake_loses_a_device_reopens_it_on_schedule_and_waits_for_samples():
    first = Source([AudioLostError("device gone")])
    second = Source([EMPTY, BLOCK])     # opens, then delivers nothing at first
    opened = []

    def reopen():
        opened.append(True)
        if len(opened) == 1:
            raise AudioError("still gone")
        return second

    piece, said, events = intake(first, reopen)
    assert piece.read(0.0, 512, 0.1).size == 0
    assert first.closed and piece.audio is None and events == ["lost", "gap"]
    assert piece.fault == "audio lost (device gone)" and said == [("audio lost (device gone)", True)]
    piece.read(0.1, 512, 0.1)                       # first retry: fails
    piece.read(0.1 + AUDIO_RETRY_S / 2, 512, 0.1)   # too soon for another
    assert len(opened) == 1
    piece.read(0.2 + AUDIO_RETRY_S, 512, 0.1)       # second retry opens it; no samples yet
    assert piece.audio is second and piece.fault == "audio reopened, waiting for samples"
    assert piece.read(0.3 + AUDIO_RETRY_S, 512, 0.1).size == 512
    assert piece.fault is None and said[-1] == ("audio back", False)
    assert piece._stats.audio_losses == 1


def test_intake_without_reopen_makes_a_lost_source_an_error():
    piece, _, _ = intake(Source([AudioLostError("pipe closed")]))
    with pytest.raises(AudioError, match="audio source failed: pipe closed"):
        piece.read(0.0, 512, 0.1)


def test_unusable_audio_is_a_fault_while_armed_said_at_most_every_report_period():
    piece, said, events = intake(Source([]))
    piece.check_usable("digital silence (all samples zero)", 0.0, armed=False)
    assert piece.fault is None and said == []             # props still: no fault
    piece.check_usable("digital silence (all samples zero)", 0.0, armed=True)
    assert piece.fault == "digital silence" and events == ["lost"]
    assert said == [("digital silence: no readings", True)]
    piece.check_usable("filling window", 0.5, armed=True)  # not yet usable
    assert piece.fault == "digital silence"
    piece.check_usable(None, 1.0, armed=True)
    assert piece.fault is None and said[-1] == ("audio usable again", False)
    piece.check_usable("digital silence", 2.0, armed=True)  # again within the period: not said
    piece.check_usable(None, 2.5, armed=True)
    assert len(said) == 2 and piece.fault is None
    piece.check_usable("digital silence", UNUSABLE_REPORT_S + 0.1, armed=True)
    assert said[-1] == ("digital silence: no readings", True)


# --------------------------------------------------------------------------- publisher
def armed_vehicle(config):
    v = VehicleState(config)
    for t, armed in ((0.0, False), (0.1, True)):
        v.on_message(m.Received(message=m.Heartbeat(
            type=m.MAV_TYPE_QUADROTOR, autopilot=m.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode=m.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0, custom_mode=4,
            system_status=m.MAV_STATE_ACTIVE), system_id=1, component_id=1, time_s=t), t)
    return v


def publisher(config=None):
    config = config or merge(CompanionConfig(), {"sensor": {"spinup_s": 0.0}})
    sent, said, stats = [], Said(), CompanionStats()
    piece = Publisher(config, armed_vehicle(config), send=sent.append, say=said,
                      time_boot_ms=lambda: 1000 + len(sent), stats=stats)
    return piece, sent, said, stats


def wall(t_s, distance_m, quality=80):
    return Estimate(t_s=t_s, distance_m=distance_m, quality=quality, std_m=0.002,
                    velocity_m_s=0.0)


def test_publisher_sends_the_wall_says_its_changes_and_keeps_the_measurement():
    piece, sent, said, stats = publisher()
    piece.publish(wall(1.0, 0.4321), arrived_s=1.0, now_s=1.01, fault=None)
    readings = [x for x in sent if isinstance(x, m.DistanceSensor)]
    assert len(readings) == 1 and readings[0].current_distance_cm == 43
    assert readings[0].signal_quality == 80 and piece.last_reading is readings[0]
    assert said.texts() == ["wall at 0.43 m"] and piece.state is SensorState.MEASURING
    assert piece.measurement.distance_m == 0.4321 and piece.measurement.t_s == 1.0
    piece.publish(Estimate(t_s=1.1, distance_m=None, quality=0), 1.1, 1.11, None)
    assert said[-1] == ("estimate lost", True) and stats.silent_updates == 1
    assert len([x for x in sent if isinstance(x, m.DistanceSensor)]) == 1   # nothing made up
    piece.publish(wall(1.2, 0.40), 1.2, 1.21, None)
    assert said[-1] == ("estimate back: 0.40 m", False) and stats.readings_sent == 2


def test_publisher_sends_nothing_under_a_fault_and_says_the_loss_at_once():
    piece, sent, said, stats = publisher()
    piece.publish(wall(1.0, 0.5), 1.0, 1.0, None)
    piece.estimate_lost_now()
    assert piece.state is SensorState.FAULT and said[-1] == ("estimate lost", True)
    n = len(sent)
    piece.publish(wall(1.1, 0.5), 1.1, 1.1, fault="audio stalled")
    assert len(sent) == n and stats.silent_updates == 1


def test_publisher_sends_the_floor_downward_with_the_next_sensor_id():
    config = merge(CompanionConfig(), {"sensor": {"spinup_s": 0.0, "report_floor": True}})
    piece, sent, _, stats = publisher(config)
    e = Estimate(t_s=1.0, distance_m=None, quality=0, floor_m=0.8, floor_std_m=0.003,
                 floor_quality=70)
    piece.publish(e, 1.0, 1.0, None)
    floor = [x for x in sent if isinstance(x, m.DistanceSensor)]
    assert len(floor) == 1 and floor[0].orientation == m.MAV_SENSOR_ROTATION_PITCH_270
    assert floor[0].id == config.sensor.id + 1 and floor[0].current_distance_cm == 80
    assert stats.floor_readings_sent == 1


# --------------------------------------------------------------------------- commands
def handler(config=None):
    config = config or CompanionConfig()
    vehicle = armed_vehicle(config)
    params = ParameterServer(config, system_id=1, component_id=config.identity.component_id)
    services = ComponentServices(config.identity.component_id, params, heartbeat=lambda: None,
                                 last_reading=lambda: None)
    sent, said, applied = [], Said(), []
    piece = CommandHandler(config, vehicle, WallHoldSupervisor(config), params, services,
                           send=sent.append, say=said,
                           apply_config=lambda c, announce: applied.append((c, announce)),
                           measurement=lambda: None, stats=CompanionStats())
    return piece, sent, said, applied


def user1(sysid, distance_m=0.4):
    return m.Received(message=m.CommandLong(
        target_system=1, target_component=191, command=MAV_CMD_USER_1,
        params=(1.0, distance_m, 0.0, 0.0, 0.0, 0.0, 0.0)), system_id=sysid, component_id=190,
        time_s=0.0)


def test_a_command_from_a_system_not_allowed_is_denied_with_the_reason():
    piece, sent, said, _ = handler()
    piece.on_command(user1(sysid=77), 1.0)
    acks = [x for x in sent if isinstance(x, m.CommandAck)]
    assert len(acks) == 1 and acks[0].result == m.MAV_RESULT_DENIED and acks[0].target_system == 77
    assert said == [("MAV_CMD_USER_1 refused: sysid 77 not allowed", True)]


def test_wall_hold_without_a_fresh_estimate_is_temporarily_rejected():
    piece, sent, said, applied = handler()
    gcs = CompanionConfig().security.gcs_system_ids[0]
    piece.on_command(user1(sysid=gcs), 1.0)
    acks = [x for x in sent if isinstance(x, m.CommandAck)]
    assert len(acks) == 1 and acks[0].result == m.MAV_RESULT_TEMPORARILY_REJECTED
    assert said and said[-1][1] is True and applied == []


def test_a_command_for_another_component_is_not_answered():
    piece, sent, said, _ = handler()
    rx = m.Received(message=m.CommandLong(target_system=1, target_component=1,
                                          command=m.MAV_CMD_REQUEST_MESSAGE,
                                          params=(0.0,) * 7), system_id=255, component_id=190,
                    time_s=0.0)
    piece.on_command(rx, 1.0)
    assert sent == [] and said == []


def test_a_parameter_set_by_an_allowed_station_reaches_every_part():
    piece, sent, _, applied = handler()
    gcs = CompanionConfig().security.gcs_system_ids[0]
    piece.on_param(m.Received(message=m.ParamSet(target_system=1, target_component=191,
                                                 param_id="ACW_HOLD_DIST", param_value=0.55,
                                                 param_type=m.MAV_PARAM_TYPE_REAL32),
                              system_id=gcs, component_id=190, time_s=0.0))
    assert len(applied) == 1 and applied[0][0].wallhold.distance_m == pytest.approx(0.55)
    assert any(isinstance(x, m.ParamValue) and x.param_id == "ACW_HOLD_DIST" for x in sent)
