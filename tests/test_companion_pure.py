"""Config, the DISTANCE_SENSOR policy and the vehicle state: pure, message by message."""

from dataclasses import replace

import pytest

from companion.process.config import CompanionConfig, SensorConfig, load_config, merge
from companion.errors import ConfigError
from companion.process.policy import COVARIANCE_UNKNOWN, SensorState, classify, reading_for
from companion.process.vehicle import VehicleState
from mavlink_bridge import messages as m

SENSOR = SensorConfig(min_distance_m=0.05, max_distance_m=1.5, spinup_s=3.0)


# --------------------------------------------------------------------------- config
def test_defaults_and_the_example_file_agree():
    assert load_config("params/companion.toml") == CompanionConfig()


def test_precedence_cli_over_environment_over_file(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[link]\nurl = "udpin:0.0.0.0:1"\n[sensor]\norientation = 25\n')
    env = {"COMPANION_LINK_URL": "udpin:0.0.0.0:2", "COMPANION_SENSOR_ID": "3"}
    c = load_config(f, environ=env)
    assert (c.link.url, c.sensor.orientation, c.sensor.id) == ("udpin:0.0.0.0:2", 25, 3)
    c = load_config(f, cli={"link": {"url": "tcp:127.0.0.1:5760"}}, environ=env)
    assert c.link.url == "tcp:127.0.0.1:5760"


@pytest.mark.parametrize("text, key", [
    ("[sensor]\nmax_distance_m = 0.01\n", "sensor.min_distance_m"),
    ("[sensor]\nfoo = 1\n", "sensor.foo"),
    ("[nosuch]\nx = 1\n", "[nosuch]"),
    ("[throttle]\nsource = \"rc\"\n", "throttle.source"),
    ("[sensor]\norientation = \"front\"\n", "sensor.orientation"),
    ("[estimation]\nwindow_s = 0\n", "window_s"),
    ("[estimation]\nbogus = 1\n", "bogus"),
    ("[link\nurl=1", "not valid TOML"),
    ("[link]\nurl = 5\n", "link.url"),
])
def test_bad_config_names_the_key(tmp_path, text, key):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(f, environ={})
    msg = str(exc.value)
    assert key in msg and "\n" not in msg and str(f) in msg


def test_missing_config_file_and_bad_environment():
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_config("/nonexistent/c.toml", environ={})
    with pytest.raises(ConfigError, match="COMPANION_NOPE_X"):
        load_config(None, environ={"COMPANION_NOPE_X": "1"})


def test_estimator_settings_pass_through():
    c = merge(CompanionConfig(), {"estimation": {"window_s": 0.25, "accel_std_m_s2": 3}})
    assert c.estimation.settings.window_s == 0.25
    assert c.estimation.settings.tracker.accel_std_m_s2 == 3.0


# --------------------------------------------------------------------------- policy
def state(**kw):
    base = dict(autopilot_known=True, armed=True, since_armed_s=10.0, fault=None,
                estimate_distance_m=None, estimate_ready=True, config=SENSOR)
    base.update(kw)
    return classify(**base)


def test_policy_table():
    assert state(autopilot_known=False) is SensorState.NO_AUTOPILOT
    assert state(armed=False, since_armed_s=None) is SensorState.DISARMED
    assert state(since_armed_s=1.0, estimate_ready=False) is SensorState.SPINNING_UP
    assert state(estimate_distance_m=0.4) is SensorState.MEASURING
    assert state() is SensorState.NO_ESTIMATE
    assert state(fault="audio lost") is SensorState.FAULT
    assert state(fault="audio lost", estimate_distance_m=0.4) is SensorState.FAULT
    # Spin-up is over after spinup_s even without a full window: no more keep-alives.
    assert state(since_armed_s=3.5, estimate_ready=False) is SensorState.NO_ESTIMATE


def test_keepalive_only_while_disarmed_or_spinning_up():
    for s in SensorState:
        r = reading_for(s, distance_m=0.4, std_m=0.001, quality=80, config=SENSOR)
        if s in (SensorState.DISARMED, SensorState.SPINNING_UP):
            assert r.keepalive and r.current_distance_cm == 151 and r.signal_quality == 1
            assert r.current_distance_cm > r.max_distance_cm      # outside its own range
            assert r.covariance_cm2 == COVARIANCE_UNKNOWN
        elif s is SensorState.MEASURING:
            assert not r.keepalive and r.current_distance_cm == 40 and r.signal_quality == 80
        else:
            assert r is None           # never a made-up value
    assert reading_for(SensorState.DISARMED, distance_m=None, std_m=None, quality=0,
                       config=replace(SENSOR, keepalive=False)) is None


def test_reading_fields():
    r = reading_for(SensorState.MEASURING, distance_m=0.02, std_m=0.004, quality=1, config=SENSOR)
    assert r.current_distance_cm == 5          # a wall closer than min is reported at min
    assert r.signal_quality == 2               # 1 would mean "invalid"
    assert r.covariance_cm2 == 1               # (0.4 cm)^2 rounded up
    r = reading_for(SensorState.MEASURING, distance_m=1.8, std_m=0.5, quality=100, config=SENSOR)
    assert r.current_distance_cm == 180 and r.covariance_cm2 == 254


# --------------------------------------------------------------------------- vehicle
def rx(message, sysid=1, compid=1, t=0.0):
    return m.Received(message=message, system_id=sysid, component_id=compid, time_s=t)


def heartbeat(armed=False, autopilot=m.MAV_AUTOPILOT_ARDUPILOTMEGA, type_=m.MAV_TYPE_QUADROTOR):
    return m.Heartbeat(type=type_, autopilot=autopilot,
                       base_mode=m.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0, custom_mode=4,
                       system_status=m.MAV_STATE_ACTIVE)


def test_vehicle_learns_its_autopilot_and_ignores_others():
    v = VehicleState(CompanionConfig())
    assert v.on_message(rx(heartbeat(type_=m.MAV_TYPE_GCS, autopilot=m.MAV_AUTOPILOT_INVALID),
                           sysid=255, compid=190), 0.0) == []
    events = v.on_message(rx(heartbeat()), 0.0)
    assert [e.kind for e in events] == ["autopilot found"] and v.system_id == 1
    assert v.on_message(rx(heartbeat(armed=True), sysid=2), 0.1) == []     # another vehicle
    assert not v.armed
    assert [e.kind for e in v.on_message(rx(heartbeat(armed=True)), 0.2)] == ["armed"]
    v.on_message(rx(m.VfrHud(0, 0, 0, 55, 0, 0), sysid=2), 0.3)            # not ours
    assert v.duty(0.3) is None
    v.on_message(rx(m.VfrHud(0, 0, 0, 55, 0, 0)), 0.3)
    assert v.duty(0.3) == pytest.approx(0.55)
    assert v.duty(0.3 + 0.6) is None                                        # stale


def test_vehicle_throttle_from_servo_outputs_and_esc_rpm():
    c = merge(CompanionConfig(), {"throttle": {"source": "servo_output_raw"}})
    v = VehicleState(c)
    v.on_message(rx(heartbeat()), 0.0)
    v.on_message(rx(m.ServoOutputRaw(0, 0, (1500, 1600, 1400, 1500) + (0,) * 12)), 0.1)
    assert v.duty(0.1) == pytest.approx(0.5)
    c = merge(CompanionConfig(), {"throttle": {"source": "esc_rpm", "rpm_max": 20000}})
    v = VehicleState(c)
    v.on_message(rx(heartbeat()), 0.0)
    v.on_message(rx(m.EscStatus(0, 0, (10000,) * 4, (0.0,) * 4, (0.0,) * 4)), 0.1)
    assert v.duty(0.1) == pytest.approx(0.25)


def test_streams_requested_then_again_after_reboot_and_after_loss():
    v = VehicleState(CompanionConfig())
    assert v.streams_to_request(0.0) == {}                 # no autopilot yet
    v.on_message(rx(heartbeat()), 0.0)
    first = v.streams_to_request(0.0)
    assert first[m.MSG_ID_VFR_HUD] == 50_000               # 20 Hz
    assert v.streams_to_request(0.5) == {}                 # asked, waiting
    assert m.MSG_ID_VFR_HUD in v.streams_to_request(2.1)   # still nothing: ask again
    for t in (2.2, 2.25, 2.3):
        v.on_message(rx(m.VfrHud(0, 0, 0, 50, 0, 0)), t)
        v.on_message(rx(m.SystemTime(0, 60_000)), t)
    assert v.streams_to_request(2.3) == {}
    # A reboot (time_boot_ms back to near zero) resets the rates: ask again.
    kinds = [e.kind for e in v.on_message(rx(m.SystemTime(0, 500)), 2.4)]
    assert kinds == ["autopilot rebooted"]
    assert m.MSG_ID_VFR_HUD in v.streams_to_request(2.4)
    # Heartbeats stop, then come back: lost, back, and the streams are requested again.
    assert [e.kind for e in v.tick(6.0)] == ["autopilot lost"]
    assert [e.kind for e in v.on_message(rx(heartbeat()), 7.0)] == ["autopilot back"]
    assert m.MSG_ID_VFR_HUD in v.streams_to_request(7.0)


def test_temperature_from_scaled_pressure_when_configured():
    c = merge(CompanionConfig(), {"temperature": {"source": "scaled_pressure"}})
    v = VehicleState(c)
    v.on_message(rx(heartbeat()), 0.0)
    assert v.temperature_c(0.0) == 20.0
    v.on_message(rx(m.ScaledPressure(1000, 1013.0, 0.0, 31.5)), 0.1)
    assert v.temperature_c(0.2) == pytest.approx(31.5)
    assert v.temperature_c(20.0) == 20.0                   # stale: back to the configured value


@pytest.mark.parametrize("text, key", [
    ('[security]\nsigning_key_hex = "zz"\n', "security.signing_key_hex"),
    ('[security]\ngcs_system_ids = [0]\n', "security.gcs_system_ids"),
    ('[security]\nsigning_passphrase = "a"\nsigning_key_hex = "' + "ab" * 32 + '"\n',
     "security.signing_passphrase"),
    ("[wallhold]\nrate_hz = 5\n", "wallhold.rate_hz"),
    ("[wallhold]\ndistance_m = 0.1\n", "wallhold.distance_m"),
])
def test_bad_security_and_wallhold_settings_name_the_key(tmp_path, text, key):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(f, environ={})
    assert key in str(exc.value) and "\n" not in str(exc.value)


def test_esc_rpm_needs_the_vehicles_own_rpm_max():
    """rpm_max is the user's motors' figure: shipped unset, a clear error with esc_rpm."""
    assert CompanionConfig().throttle.rpm_max == 0.0
    with pytest.raises(ConfigError, match="throttle.rpm_max is not set") as exc:
        merge(CompanionConfig(), {"throttle": {"source": "esc_rpm"}})
    assert "\n" not in str(exc.value)
    merge(CompanionConfig(), {"throttle": {"source": "esc_rpm", "rpm_max": 18000}})
    merge(CompanionConfig(), {"throttle": {"source": "vfr_hud"}})     # not needed there
