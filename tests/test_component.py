"""What every MAVLink component answers (companion.process.component), the FTP server
(mavlink_bridge.ftp), the packed parameter file, parameter encodings, and frames of
messages the dialect does not know: message by message, no sockets."""

from __future__ import annotations

import struct

import pytest

from companion.process.component import ComponentServices, software_version
from companion.process.config import CompanionConfig, merge
from companion.process.params import PARAMETERS, ParameterServer
from mavlink_bridge import codec, ftp
from mavlink_bridge import messages as m

GCS = (255, 190)


def services(last_reading=None, bytewise=False, **sensor):
    config = merge(CompanionConfig(), {"sensor": sensor}) if sensor else CompanionConfig()
    params = ParameterServer(config, system_id=1, component_id=191, bytewise=bytewise)
    hb = m.Heartbeat(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0,
                     m.MAV_STATE_ACTIVE)
    return ComponentServices(191, params, heartbeat=lambda: hb, last_reading=lambda: last_reading)


def command(cmd, *params, target=(1, 191), kind=m.CommandLong):
    if kind is m.CommandLong:
        msg = m.CommandLong(*target, cmd, 0, params)
    else:
        msg = m.CommandInt(*target, cmd, params=params[:4])
    return m.Received(msg, *GCS, 0.0)


# ------------------------------------------------------------------ commands


@pytest.mark.parametrize("kind", [m.CommandLong, m.CommandInt])
def test_unknown_command_to_us_is_unsupported_and_a_broadcast_gets_nothing(kind):
    s = services()
    answer = s.command(command(m.MAV_CMD_USER_2, 1, kind=kind), 1)
    assert [type(x) for x in answer.messages] == [m.CommandAck]
    ack = answer.messages[0]
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == \
        (m.MAV_CMD_USER_2, m.MAV_RESULT_UNSUPPORTED, *GCS)
    for target in ((0, 0), (1, 0), (0, 191)):
        assert s.command(command(m.MAV_CMD_USER_2, 1, target=target, kind=kind), 1).messages == ()
    assert s.command(command(m.MAV_CMD_USER_2, 1, target=(2, 191)), 1) is None
    assert s.command(command(m.MAV_CMD_USER_2, 1, target=(1, 1)), 1) is None


def test_request_message_acks_first_then_sends():
    reading = m.DistanceSensor(10, 5, 150, 40, 1, 0, 0, 0)
    s = services(last_reading=reading)
    for msg_id, cls in ((m.MSG_ID_HEARTBEAT, m.Heartbeat), (m.MSG_ID_PROTOCOL_VERSION,
                                                             m.ProtocolVersion),
                        (m.MSG_ID_AUTOPILOT_VERSION, m.AutopilotVersion),
                        (m.MSG_ID_DISTANCE_SENSOR, m.DistanceSensor)):
        out = s.command(command(m.MAV_CMD_REQUEST_MESSAGE, msg_id), 1).messages
        assert [type(x) for x in out] == [m.CommandAck, cls], msg_id
        assert out[0].result == m.MAV_RESULT_ACCEPTED
    assert s.command(command(m.MAV_CMD_REQUEST_MESSAGE, m.MSG_ID_DISTANCE_SENSOR), 1) \
        .messages[1] == reading
    out = s.command(command(m.MAV_CMD_REQUEST_MESSAGE, 24), 1).messages    # GPS_RAW_INT
    assert [x.result for x in out] == [m.MAV_RESULT_DENIED]
    assert s.command(command(m.MAV_CMD_REQUEST_MESSAGE, 24, target=(0, 0)), 1).messages == ()
    out = services().command(command(m.MAV_CMD_REQUEST_MESSAGE, m.MSG_ID_DISTANCE_SENSOR), 1)
    assert [x.result for x in out.messages] == [m.MAV_RESULT_TEMPORARILY_REJECTED]


def test_autopilot_version_says_the_encoding_in_use():
    caps = services().autopilot_version().capabilities
    assert caps & m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert not caps & m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    caps = services(bytewise=True).autopilot_version().capabilities
    assert caps & m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert not caps & m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert software_version("1.2.3") == 0x010203FF


# ------------------------------------------------------------------ parameter encoding


def test_integer_parameters_c_cast_for_ardupilot_bytewise_for_px4():
    config = merge(CompanionConfig(), {"sensor": {"id": 3, "orientation": 25}})
    c_cast = ParameterServer(config, system_id=1, component_id=191)
    assert c_cast.value_message("ACW_ORIENT").param_value == 25.0
    bytewise = ParameterServer(config, system_id=1, component_id=191, bytewise=True)
    value = bytewise.value_message("ACW_ORIENT").param_value
    assert struct.pack("<f", value) == struct.pack("<i", 25)
    # Floats are floats either way.
    assert bytewise.value_message("ACW_HOLD_DIST").param_value == pytest.approx(0.5)
    # A bytewise write of 7 sets 7; a C-cast 7.0 on a PX4 vehicle is 1.1e9 bits: refused.
    seven = struct.unpack("<f", struct.pack("<i", 7))[0]
    result = bytewise.handle(m.ParamSet(1, 191, "ACW_SENSOR_ID", seven, m.MAV_PARAM_TYPE_INT32))
    assert result.changed == {"sensor": {"id": 7}} and result.config.sensor.id == 7
    assert struct.pack("<f", result.replies[0].param_value) == struct.pack("<i", 7)
    result = bytewise.handle(m.ParamSet(1, 191, "ACW_SENSOR_ID", 7.0, m.MAV_PARAM_TYPE_INT32))
    assert result.error is not None and result.config is None
    # And the same C-cast write on ArduPilot is taken.
    result = c_cast.handle(m.ParamSet(1, 191, "ACW_SENSOR_ID", 7.0, m.MAV_PARAM_TYPE_INT32))
    assert result.config.sensor.id == 7


def decode_param_file(data: bytes):
    """An independent reader of ArduPilot's param.pck (as MAVProxy's param_ftp reads it)."""
    magic, count, total = struct.unpack_from("<HHH", data)
    with_defaults = magic == 0x671C
    assert magic in (0x671B, 0x671C) and count == total
    i, last, out = 6, b"", {}
    while i < len(data):
        if data[i] == 0:
            i += 1
            continue
        ptype, plen = data[i], data[i + 1]
        flags, ptype = ptype >> 4, ptype & 15
        size, fmt = {1: (1, "<b"), 2: (2, "<h"), 3: (4, "<i"), 4: (4, "<f")}[ptype]
        common, suffix = plen & 15, (plen >> 4) + 1
        name = last[:common] + data[i + 2:i + 2 + suffix]
        i += 2 + suffix
        value = struct.unpack_from(fmt, data, i)[0]
        i += size
        default = value
        if with_defaults and flags & 1:
            default = struct.unpack_from(fmt, data, i)[0]
            i += size
        out[name.decode()] = (value, default)
        last = name
    assert len(out) == total
    return out


def test_param_file_holds_every_parameter_with_its_default():
    config = merge(CompanionConfig(), {"wallhold": {"kp_1_s": 0.8}, "sensor": {"orientation": 25}})
    server = ParameterServer(config, system_id=1, component_id=191, bytewise=True)
    plain = decode_param_file(server.param_file())
    assert set(plain) == {p.param_id for p in PARAMETERS}
    assert plain["ACW_HOLD_KP"][0] == pytest.approx(0.8)
    assert plain["ACW_ORIENT"][0] == 25            # an integer, whatever the encoding
    defaults = decode_param_file(server.param_file(with_defaults=True))
    assert defaults["ACW_HOLD_KP"] == (pytest.approx(0.8),
                                       pytest.approx(CompanionConfig().wallhold.kp_1_s))
    assert defaults["ACW_ORIENT"] == (25, 0)
    assert defaults["ACW_HOLD_DIST"][0] == defaults["ACW_HOLD_DIST"][1]


# ------------------------------------------------------------------ FTP


def request(opcode, seq=1, session=0, size=0, offset=0, data=b""):
    return ftp.FtpPacket(seq, session, opcode, size or len(data), 0, 0, offset, data).pack() \
        + bytes(251 - ftp.HEADER_BYTES - len(data))


def replies(server, payload):
    return [ftp.FtpPacket.unpack(p) for p in server.handle(payload)]


def test_ftp_serves_the_param_file_by_burst_and_by_read():
    content = bytes(range(256)) * 3            # 768 bytes: 4 packets of 239 at most
    server = ftp.FtpServer(lambda path: content if path == "@PARAM/param.pck" else None)
    (ack,) = replies(server, request(ftp.OP_OPEN_FILE_RO, seq=10, session=3,
                                     data=b"@PARAM/param.pck"))
    assert (ack.opcode, ack.req_opcode, ack.seq, ack.session) == (ftp.OP_ACK, ftp.OP_OPEN_FILE_RO,
                                                                 11, 3)
    assert struct.unpack("<I", ack.data) == (len(content),)
    burst = replies(server, request(ftp.OP_BURST_READ_FILE, seq=11, session=3, size=239))
    assert b"".join(p.data for p in burst) == content
    assert [p.offset for p in burst] == [0, 239, 478, 717]
    assert [p.burst_complete for p in burst] == [0, 0, 0, 1]
    assert [p.seq for p in burst] == [12, 13, 14, 15]
    (eof,) = replies(server, request(ftp.OP_BURST_READ_FILE, seq=16, session=3, size=239,
                                     offset=len(content)))
    assert (eof.opcode, eof.data) == (ftp.OP_NAK, bytes([ftp.ERR_EOF]))
    (chunk,) = replies(server, request(ftp.OP_READ_FILE, seq=17, session=3, size=100, offset=700))
    assert chunk.data == content[700:800]
    (done,) = replies(server, request(ftp.OP_TERMINATE_SESSION, seq=18, session=3))
    assert done.opcode == ftp.OP_ACK
    (gone,) = replies(server, request(ftp.OP_READ_FILE, seq=19, session=3, size=10))
    assert gone.data == bytes([ftp.ERR_INVALID_SESSION])


def test_ftp_naks_what_it_does_not_have_or_do_and_repeats_lost_replies():
    server = ftp.FtpServer(lambda path: None, lambda path: [("@PARAM", None)] if path == "/" else None)
    (nak,) = replies(server, request(ftp.OP_OPEN_FILE_RO, data=b"/APM/nothing"))
    assert (nak.opcode, nak.data) == (ftp.OP_NAK, bytes([ftp.ERR_FILE_NOT_FOUND]))
    for op in (ftp.OP_CREATE_FILE, ftp.OP_WRITE_FILE, ftp.OP_REMOVE_FILE, ftp.OP_RENAME):
        (nak,) = replies(server, request(op, seq=op, data=b"x"))
        assert nak.data == bytes([ftp.ERR_FILE_PROTECTED]), op
    (nak,) = replies(server, request(99, seq=50))
    assert nak.data == bytes([ftp.ERR_UNKNOWN_COMMAND])
    (listing,) = replies(server, request(ftp.OP_LIST_DIRECTORY, seq=60, data=b"/"))
    assert listing.data == b"D@PARAM\0"
    # The same request again (our reply was lost): the same reply, not executed twice.
    again = server.handle(request(ftp.OP_LIST_DIRECTORY, seq=60, data=b"/"))
    assert [ftp.FtpPacket.unpack(p) for p in again] == [listing]
    assert replies(server, b"\x00" * 5) == []      # not even a header


def test_ftp_through_the_component_answers_the_requester_only_when_addressed():
    s = services()
    rx = m.Received(m.FileTransferProtocol(0, 1, 191, request(ftp.OP_OPEN_FILE_RO,
                                                              data=b"@PARAM/param.pck")), *GCS, 0.0)
    (reply,) = s.file_transfer(rx, 1)
    assert (reply.target_system, reply.target_component) == GCS
    assert ftp.FtpPacket.unpack(reply.payload).opcode == ftp.OP_ACK
    other = m.Received(m.FileTransferProtocol(0, 1, 1, request(ftp.OP_OPEN_FILE_RO,
                                                               data=b"@PARAM/param.pck")), *GCS, 0.0)
    assert s.file_transfer(other, 1) == ()


# ------------------------------------------------------------------ unknown messages


def unknown_frame(msg_id: int = 410, payload: bytes = bytes(range(20)), crc_extra: int = 160):
    d = codec.dialect()
    header = bytes([0xFD, len(payload), 0, 0, 5, 1, 1]) + struct.pack("<I", msg_id)[:3]
    crc = d.x25crc(bytearray(header[1:] + payload) + bytes([crc_extra])).crc
    return header + payload + struct.pack("<H", crc)


def test_frames_of_unknown_messages_are_counted_apart_and_hide_nothing():
    heartbeat = codec.Encoder(1, 1).encode(m.Heartbeat(2, 12, 0, 0, 4))
    framer = codec.Framer()
    # A PX4 EVENT-like frame whose payload holds a whole valid frame: both counted right.
    out = framer.feed(unknown_frame() + unknown_frame(payload=b"\x00" * 4 + heartbeat) + heartbeat,
                      end_of_datagram=True)
    assert [type(x[0]) for x in out] == [m.Heartbeat, m.Heartbeat]
    assert framer.unknown_messages == 2 and framer.bad_frames == 0
    junk = bytearray(unknown_frame())
    junk[-1] ^= 0x5A
    framer = codec.Framer()
    framer.feed(bytes(junk), end_of_datagram=True)
    # Its checksum fits no CRC extra: junk, as before (the odds it fits one are 1/256).
    assert framer.unknown_messages == 0 and framer.bad_frames >= 1
