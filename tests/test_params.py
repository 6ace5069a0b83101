"""The companion's MAVLink parameters: protocol logic, wire round trips, TOML persistence."""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import replace

import pytest

from companion.process import params
from companion.process.config import CompanionConfig, load_config, merge
from companion.errors import ConfigError
from companion.process.params import PARAMETERS, ParameterServer, persist, short_float
from mavlink_bridge import messages as mm
from mavlink_bridge.codec import Encoder, Framer
from mavlink_bridge.messages import (ParamRequestList, ParamRequestRead, ParamSet, ParamValue,
                                     float32)

SYS = 1
COMP = mm.MAV_COMP_ID_ONBOARD_COMPUTER
GCS = (255, 190)

EXPECTED = {
    "ACW_HOLD_DIST": ("wallhold", "distance_m", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_HOLD_KP": ("wallhold", "kp_1_s", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_HOLD_KI": ("wallhold", "ki_1_s2", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_HOLD_KD": ("wallhold", "kd", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_HOLD_FF": ("wallhold", "ff", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_HOLD_VMAX": ("wallhold", "max_speed_m_s", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_HOLD_AMAX": ("wallhold", "max_accel_m_s2", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_HOLD_DBAND": ("wallhold", "deadband_m", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_HOLD_SAFE": ("wallhold", "min_safe_m", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_HOLD_LOST": ("wallhold", "lost_timeout_s", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_HOLD_BRAKE": ("wallhold", "brake_s", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_MIN_DIST": ("sensor", "min_distance_m", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_MAX_DIST": ("sensor", "max_distance_m", mm.MAV_PARAM_TYPE_REAL32),
    "ACW_ORIENT": ("sensor", "orientation", mm.MAV_PARAM_TYPE_INT32),
    "ACW_SENSOR_ID": ("sensor", "id", mm.MAV_PARAM_TYPE_INT32),
    "ACW_HOLD_COAST": ("wallhold", "coast_s", mm.MAV_PARAM_TYPE_REAL32),
}


def server(config=None) -> ParameterServer:
    return ParameterServer(config or CompanionConfig(), system_id=SYS, component_id=COMP)


def current(config, param_id):
    section, key, _ = EXPECTED[param_id]
    return getattr(getattr(config, section), key)


# ------------------------------------------------------------------------ protocol


def test_table_ids_keys_and_types():
    assert [(p.param_id, p.section, p.key, p.param_type) for p in PARAMETERS] == [
        (pid, *rest) for pid, rest in EXPECTED.items()]
    for p in PARAMETERS:
        assert len(p.param_id) <= 16 and p.param_id == p.param_id.upper()
        # Each key exists in the config and has the type the parameter claims.
        value = current(CompanionConfig(), p.param_id)
        assert isinstance(value, int if p.param_type == mm.MAV_PARAM_TYPE_INT32 else float)
        assert not isinstance(value, bool)


def test_request_list_returns_every_parameter_with_count_index_and_type():
    config = merge(CompanionConfig(), {"sensor": {"orientation": 25, "id": 3}})
    result = server(config).handle(ParamRequestList(SYS, COMP))
    assert [r.param_id for r in result.replies] == list(EXPECTED)
    assert [r.param_index for r in result.replies] == list(range(len(EXPECTED)))
    assert {r.param_count for r in result.replies} == {len(EXPECTED)}
    for r in result.replies:
        assert r.param_type == EXPECTED[r.param_id][2]
        # C-cast encoding: integers as their float value, floats as float32.
        assert r.param_value == float32(float(current(config, r.param_id)))
    values = {r.param_id: r.param_value for r in result.replies}
    assert values["ACW_ORIENT"] == 25.0 and values["ACW_SENSOR_ID"] == 3.0
    assert values["ACW_HOLD_DIST"] == float32(0.5)
    assert result.config is None and result.changed == {} and result.error is None


@pytest.mark.parametrize("target", [(SYS, COMP), (0, COMP), (SYS, 0), (0, 0)])
def test_broadcast_targets_are_answered(target):
    assert len(server().handle(ParamRequestList(*target)).replies) == len(EXPECTED)


@pytest.mark.parametrize("message", [
    ParamRequestList(2, COMP),                            # another vehicle
    ParamRequestList(SYS, mm.MAV_COMP_ID_AUTOPILOT1),     # the autopilot's parameters
    ParamRequestRead(SYS, 1, "ACW_HOLD_DIST"),
    ParamSet(2, COMP, "ACW_HOLD_DIST", 0.8, mm.MAV_PARAM_TYPE_REAL32),
    ParamRequestRead(SYS, COMP, "NO_SUCH_PARAM"),         # unknown ids: no answer (ArduPilot)
    ParamRequestRead(SYS, COMP, "", len(EXPECTED)),       # index out of range
    ParamSet(SYS, COMP, "NO_SUCH_PARAM", 1.0, mm.MAV_PARAM_TYPE_REAL32),
    mm.Heartbeat(6, 8, 0, 0, 4),
])
def test_messages_not_for_us_get_nothing(message):
    s = server()
    result = s.handle(message)
    assert result.replies == () and result.config is None and result.changed == {}
    assert result.error is None
    assert s.config == CompanionConfig()


def test_unknown_system_id_answers_only_broadcasts():
    s = ParameterServer(CompanionConfig(), system_id=0, component_id=COMP)
    assert s.handle(ParamRequestList(SYS, COMP)).replies == ()
    assert len(s.handle(ParamRequestList(0, COMP)).replies) == len(EXPECTED)
    s.set_system_id(SYS)
    assert len(s.handle(ParamRequestList(SYS, COMP)).replies) == len(EXPECTED)


def test_read_by_id_and_by_index():
    s = server()
    by_id = s.handle(ParamRequestRead(SYS, COMP, "ACW_MAX_DIST")).replies
    assert by_id == (ParamValue("ACW_MAX_DIST", float32(1.5), mm.MAV_PARAM_TYPE_REAL32,
                                len(EXPECTED), 12),)
    # An index other than -1 wins over the id (the protocol says the id is then ignored).
    by_index = s.handle(ParamRequestRead(SYS, COMP, "ACW_HOLD_DIST", 13)).replies
    assert [(r.param_id, r.param_value, r.param_type) for r in by_index] == [
        ("ACW_ORIENT", 0.0, mm.MAV_PARAM_TYPE_INT32)]
    assert s.handle(ParamRequestRead(SYS, COMP, "acw_hold_kp")).replies[0].param_id == "ACW_HOLD_KP"


def test_set_accepted_updates_config_and_replies_with_new_value():
    s = server()
    result = s.handle(ParamSet(SYS, COMP, "ACW_HOLD_DIST", float32(0.35), mm.MAV_PARAM_TYPE_REAL32))
    assert result.error is None and result.status is None
    # The config holds what the user typed, not the float32 0.3499999940395355.
    assert result.config.wallhold.distance_m == 0.35
    assert result.changed == {"wallhold": {"distance_m": 0.35}}
    assert s.config is result.config
    assert result.replies == (ParamValue("ACW_HOLD_DIST", float32(0.35), mm.MAV_PARAM_TYPE_REAL32,
                                         len(EXPECTED), 0),)
    assert s.handle(ParamRequestRead(SYS, COMP, "ACW_HOLD_DIST")).replies == result.replies
    # Everything else is as before.
    assert merge(result.config, {"wallhold": {"distance_m": 0.5}}) == CompanionConfig()


def test_set_integer_parameter():
    s = server()
    result = s.handle(ParamSet(SYS, COMP, "ACW_ORIENT", 25.0, mm.MAV_PARAM_TYPE_INT32))
    assert result.config.sensor.orientation == 25
    assert isinstance(result.config.sensor.orientation, int)
    assert result.changed == {"sensor": {"orientation": 25}}
    assert result.replies[0].param_value == 25.0


def test_float32_round_trip_is_not_a_change():
    config = merge(CompanionConfig(), {"wallhold": {"kp_1_s": 0.3}})
    s = server(config)
    for _ in range(3):
        result = s.handle(ParamSet(SYS, COMP, "ACW_HOLD_KP", float32(0.3), mm.MAV_PARAM_TYPE_REAL32))
        assert result.config is None and result.changed == {} and result.error is None
        assert result.replies[0].param_value == float32(0.3)     # still acknowledged
    assert s.config is config
    # Set once, then again: only the first is a change.
    assert config.wallhold.kd != 0.7
    first = s.handle(ParamSet(SYS, COMP, "ACW_HOLD_KD", float32(0.7), 9))
    second = s.handle(ParamSet(SYS, COMP, "ACW_HOLD_KD", float32(0.7), 9))
    assert first.changed == {"wallhold": {"kd": 0.7}} and second.changed == {}


@pytest.mark.parametrize("param_id, value, key, why", [
    ("ACW_HOLD_DIST", 3.0, "wallhold.distance_m", "out of range"),           # above max_distance_m
    ("ACW_HOLD_VMAX", -1.0, "wallhold.max_speed_m_s", "out of range"),
    ("ACW_MAX_DIST", 0.3, "wallhold.distance_m", "out of range"),            # below the hold distance
    ("ACW_SENSOR_ID", 300.0, "sensor.id", "out of range"),
    ("ACW_ORIENT", 2.5, "sensor.orientation", "whole number"),
    ("ACW_HOLD_KP", math.nan, "ACW_HOLD_KP", "not a finite number"),
    ("ACW_HOLD_KP", math.inf, "ACW_HOLD_KP", "not a finite number"),
    # A byte-wise (PX4-style) encoded INT32 25 is a denormal float: refused, not set to 0.
    ("ACW_ORIENT", 3.503246160812043e-44, "sensor.orientation", "whole number"),
])
def test_set_refused_replies_unchanged_value_and_names_the_key(param_id, value, key, why):
    config = CompanionConfig()
    s = server(config)
    result = s.handle(ParamSet(SYS, COMP, param_id, value, EXPECTED[param_id][2]))
    assert result.config is None and result.changed == {}
    assert s.config is config
    assert len(result.replies) == 1
    assert result.replies[0].param_id == param_id
    assert result.replies[0].param_value == float32(float(current(config, param_id)))
    assert result.error.startswith(f"{param_id} = ") and "refused" in result.error
    assert key in result.error and why in result.error and "\n" not in result.error
    assert result.status.severity == mm.MAV_SEVERITY_WARNING
    assert len(result.status.text.encode()) <= mm.STATUSTEXT_MAX_BYTES
    assert param_id in result.status.text


def test_refusal_message_reads_like_the_example():
    result = server().handle(ParamSet(SYS, COMP, "ACW_HOLD_DIST", 3.0, 9))
    assert result.error == ("ACW_HOLD_DIST = 3.0 refused: wallhold.distance_m = 3.0 "
                            "is out of range")


def test_set_config_from_elsewhere_is_seen_and_announced():
    s = server()
    new = merge(CompanionConfig(), {"wallhold": {"distance_m": 0.8}})
    announced = s.set_config(new)
    assert [(m.param_id, m.param_value) for m in announced] == [("ACW_HOLD_DIST", float32(0.8))]
    assert s.handle(ParamRequestRead(SYS, COMP, "ACW_HOLD_DIST")).replies == announced
    assert s.value_message("ACW_HOLD_DIST") == announced[0]
    assert s.set_config(new) == ()
    with pytest.raises(KeyError):
        s.value_message("NOPE")


def test_short_float():
    assert short_float(float32(0.35)) == 0.35
    assert short_float(float32(1.234567)) == 1.234567
    assert short_float(22000.0) == 22000.0
    for v in (0.1, 0.3, 1e-5, 3.0, 1.2345678):
        assert float32(short_float(float32(v))) == float32(v)


# ---------------------------------------------------------------------- over the wire


def _through_wire(encoder: Encoder, framer: Framer, messages) -> list:
    data = b"".join(encoder.encode(m) for m in messages)
    return framer.feed(data, end_of_datagram=True)


def test_round_trip_over_real_mavlink_bytes():
    gcs, companion = Encoder(*GCS), Encoder(SYS, COMP)
    at_companion, at_gcs = Framer(), Framer()
    s = server()

    def exchange(request):
        [(received, sysid, compid)] = _through_wire(gcs, at_companion, [request])
        assert (sysid, compid) == GCS
        if isinstance(request, ParamSet):      # the value crosses as float32
            request = replace(request, param_value=float32(request.param_value))
        assert received == request
        result = s.handle(received)
        decoded = _through_wire(companion, at_gcs, result.replies)
        assert [(sysid, compid) for _, sysid, compid in decoded] == [(SYS, COMP)] * len(decoded)
        got = [m for m, _, _ in decoded]
        assert got == list(result.replies)     # ids, types, values, count, index survive
        return result, got

    _, listed = exchange(ParamRequestList(SYS, COMP))
    assert [m.param_id for m in listed] == list(EXPECTED)
    assert [m.param_type for m in listed] == [t for _, _, t in EXPECTED.values()]

    result, [reply] = exchange(ParamSet(SYS, COMP, "ACW_HOLD_DIST", 0.35, mm.MAV_PARAM_TYPE_REAL32))
    assert result.config.wallhold.distance_m == 0.35
    assert reply.param_value == float32(0.35) and reply.param_id == "ACW_HOLD_DIST"
    again, _ = exchange(ParamSet(SYS, COMP, "ACW_HOLD_DIST", 0.35, mm.MAV_PARAM_TYPE_REAL32))
    assert again.changed == {}

    result, [reply] = exchange(ParamSet(SYS, COMP, "ACW_ORIENT", 25, mm.MAV_PARAM_TYPE_INT32))
    assert result.config.sensor.orientation == 25 and reply.param_value == 25.0

    _, [reply] = exchange(ParamRequestRead(SYS, COMP, "", 14))
    assert reply.param_id == "ACW_SENSOR_ID"


def test_sixteen_char_id_has_no_nul_on_the_wire():
    pid = "ACW_ABCDEFGHIJKL"
    assert len(pid) == 16
    frame = Encoder(SYS, COMP).encode(ParamValue(pid, 1.5, mm.MAV_PARAM_TYPE_REAL32, 20, 3))
    payload = frame[10:10 + frame[1]]          # MAVLink 2 header: 10 bytes
    # PARAM_VALUE payload: float value, uint16 count, uint16 index, char[16] id, uint8 type.
    assert payload[8:24] == pid.encode() and payload[24] == mm.MAV_PARAM_TYPE_REAL32
    [(decoded, _, _)] = Framer().feed(frame)
    assert decoded.param_id == pid
    # The longest id of the table, likewise.
    longest = max((p.param_id for p in PARAMETERS), key=len)
    [(decoded, _, _)] = Framer().feed(Encoder(*GCS).encode(ParamRequestRead(SYS, COMP, longest)))
    assert server().handle(decoded).replies[0].param_id == longest


# ----------------------------------------------------------------------- persistence

TOML = """\
# Companion settings (top comment)

[sensor]                 # the DISTANCE_SENSOR the autopilot sees
id = 0
orientation = 0          # 0 forward, 25 down
max_distance_m = 1.5

# --- wall-hold ---------------------------------------------------------------
[wallhold]               # wall-hold section comment
engage = false
distance_m = 0.5         # set distance (ACW_HOLD_DIST)
kp_1_s = 1.2             # gain

[logging]
level = "info"
"""


@pytest.fixture
def toml_path(tmp_path):
    path = tmp_path / "companion.toml"
    path.write_text(TOML)
    return path


def test_persist_changes_only_the_value_keeping_comments(toml_path):
    result = server().handle(ParamSet(SYS, COMP, "ACW_HOLD_DIST", float32(0.35), 9))
    persist(toml_path, result.changed)
    text = toml_path.read_text()
    expected = TOML.replace("distance_m = 0.5         # set distance",
                            "distance_m = 0.35        # set distance")
    assert text == expected
    assert load_config(toml_path, environ={}).wallhold.distance_m == 0.35


def test_persist_integer_and_several_keys(toml_path):
    persist(toml_path, {"sensor": {"orientation": 25}, "wallhold": {"kp_1_s": 2.5}})
    text = toml_path.read_text()
    assert "orientation = 25         # 0 forward, 25 down\n" in text
    assert "kp_1_s = 2.5             # gain\n" in text
    assert text.replace("25        ", "0         ").replace("2.5 ", "1.2 ") == TOML


def test_persist_adds_missing_key_and_section(toml_path):
    persist(toml_path, {"wallhold": {"kd": float32(0.25)}, "temperature": {"temperature_c": 31.5},
                        "sensor": {"min_distance_m": 0.1}})
    text = toml_path.read_text()
    # A new key goes after its section's last key, not after the comment that
    # introduces the next section.
    assert "max_distance_m = 1.5\nmin_distance_m = 0.1\n\n# --- wall-hold" in text
    assert "kp_1_s = 1.2             # gain\nkd = 0.25\n\n[logging]" in text
    assert text.rstrip().endswith("[temperature]\ntemperature_c = 31.5")
    # Nothing else moved.
    kept = text.replace("min_distance_m = 0.1\n", "").replace("kd = 0.25\n", "")
    assert kept.split("\n[temperature]")[0].rstrip("\n") == TOML.rstrip("\n")
    data = tomllib.loads(text)
    assert data["wallhold"]["kd"] == 0.25 and data["temperature"] == {"temperature_c": 31.5}
    assert data["logging"] == {"level": "info"}
    config = load_config(toml_path, environ={})
    assert config.wallhold.kd == 0.25 and config.temperature.temperature_c == 31.5
    assert config.sensor.min_distance_m == 0.1


def test_persist_keeps_file_mode(toml_path):
    os.chmod(toml_path, 0o640)
    persist(toml_path, {"wallhold": {"kp_1_s": 2.0}})
    assert os.stat(toml_path).st_mode & 0o777 == 0o640
    assert [p.name for p in toml_path.parent.iterdir()] == ["companion.toml"]


@pytest.mark.parametrize("fail", ["replace", "fsync", "write"])
def test_persist_is_atomic_when_the_write_fails(toml_path, monkeypatch, fail):
    before = toml_path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError(28, "No space left on device")

    if fail == "replace":
        monkeypatch.setattr(params.os, "replace", boom)
    elif fail == "fsync":
        monkeypatch.setattr(params.os, "fsync", boom)
    else:
        real_fdopen = os.fdopen

        class Full:
            def __init__(self, f):
                self._f = f

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                self._f.close()

            def write(self, text):
                self._f.write(text[: len(text) // 2])     # half written, then the disk is full
                raise OSError(28, "No space left on device")

            def __getattr__(self, name):
                return getattr(self._f, name)

        monkeypatch.setattr(params.os, "fdopen", lambda *a, **k: Full(real_fdopen(*a, **k)))
    with pytest.raises(ConfigError) as err:
        persist(toml_path, {"wallhold": {"distance_m": 0.35}})
    message = str(err.value)
    assert str(toml_path) in message and "No space left" in message and "\n" not in message
    assert toml_path.read_bytes() == before
    assert [p.name for p in toml_path.parent.iterdir()] == ["companion.toml"]   # no temp left


def test_persist_missing_file(tmp_path):
    path = tmp_path / "absent.toml"
    with pytest.raises(ConfigError) as err:
        persist(path, {"wallhold": {"distance_m": 0.35}})
    assert str(err.value) == f"{path}: no such configuration file"
    assert not path.exists()


def test_persist_malformed_file_is_left_untouched(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[wallhold]\ndistance_m = = 0.5\n")
    with pytest.raises(ConfigError) as err:
        persist(path, {"wallhold": {"distance_m": 0.35}})
    message = str(err.value)
    assert message.startswith(f"{path}: not valid TOML") and "\n" not in message
    assert path.read_text() == "[wallhold]\ndistance_m = = 0.5\n"


def test_persist_section_that_is_not_a_table(tmp_path):
    path = tmp_path / "odd.toml"
    path.write_text("wallhold = 3\n")
    with pytest.raises(ConfigError, match="wallhold is not a table"):
        persist(path, {"wallhold": {"distance_m": 0.35}})
    assert path.read_text() == "wallhold = 3\n"


def test_persist_unwritable_file(toml_path, monkeypatch):
    before = toml_path.read_bytes()
    # Tests may run as root, for whom every file is writable: ask os.access to say no.
    monkeypatch.setattr(params.os, "access", lambda path, mode: False)
    with pytest.raises(ConfigError, match="not writable"):
        persist(toml_path, {"wallhold": {"distance_m": 0.35}})
    assert toml_path.read_bytes() == before


def test_persist_follows_a_symlink(tmp_path):
    real = tmp_path / "real.toml"
    real.write_text(TOML)
    link = tmp_path / "link.toml"
    link.symlink_to(real)
    persist(link, {"wallhold": {"kp_1_s": 2.0}})
    assert link.is_symlink()
    assert tomllib.loads(real.read_text())["wallhold"]["kp_1_s"] == 2.0


def test_persist_real_example_config(tmp_path):
    """The installed params/companion.toml: one changed line per changed key."""
    from companion.process.config import DEFAULT_CONFIG_PATH
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    original = open(os.path.join(root, DEFAULT_CONFIG_PATH), encoding="utf-8").read()
    path = tmp_path / "companion.toml"
    path.write_text(original)
    persist(path, {"wallhold": {"distance_m": short_float(float32(0.35))}})
    old_lines, new_lines = original.splitlines(), path.read_text().splitlines()
    assert len(old_lines) == len(new_lines)
    diff = [(a, b) for a, b in zip(old_lines, new_lines) if a != b]
    assert len(diff) == 1
    old, new = diff[0]
    assert new.startswith("distance_m = 0.35 ") and old.startswith("distance_m = ")
    assert new.index("#") == old.index("#")       # the comment stays in its column
