"""``companion run``: configuration, audio and link opened, the loop started.

Exit status: 0 after a clean stop (SIGINT/SIGTERM, ``--duration-s``, end of a WAV or
of stdin), 2 for a user error at start (configuration, table, audio device, link
URL), 1 for anything else.
"""

from __future__ import annotations

import logging
import logging.handlers
import signal
import time

log = logging.getLogger("companion")


def _cli_overrides(args) -> dict:
    o = {
        "link": {"url": args.link, "baud": args.baud},
        "audio": {"source": args.audio, "sample_rate_hz": args.sample_rate},
        # An explicit id is the vehicle's: speak with it and follow only its autopilot.
        "identity": ({"system_id": args.system_id, "follow_autopilot": False}
                     if args.system_id is not None else {}),
        "sensor": {"orientation": args.orientation},
        "estimation": {"calibration": args.calibration, "method": args.method},
        "logging": {"file": args.log_file},
        "wallhold": ({"engage": True, "distance_m": args.wall_hold}
                     if getattr(args, "wall_hold", None) is not None else {}),
    }
    return {section: {k: v for k, v in values.items() if v is not None}
            for section, values in o.items()}


def _file_logging(config) -> None:
    lc = config.logging
    root = logging.getLogger()
    root.setLevel(min(root.level, getattr(logging, lc.level.upper())))
    if lc.file:
        handler = logging.handlers.RotatingFileHandler(lc.file, maxBytes=lc.file_max_bytes,
                                                       backupCount=lc.file_backups)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)


def signing_config(security):
    """The link's :class:`~mavlink_bridge.SigningConfig` from ``[security]``, or None."""
    from companion.errors import ConfigError, SigningKeyError
    from mavlink_bridge import SigningConfig, key_from_hex, key_from_passphrase

    if not (security.signing_passphrase or security.signing_key_hex):
        return None
    try:
        key = (key_from_passphrase(security.signing_passphrase) if security.signing_passphrase
               else key_from_hex(security.signing_key_hex))
        # Unsigned frames still arrive (telemetry from an autopilot that does not sign):
        # the companion refuses unsigned commands and parameter writes itself.
        config = SigningConfig(key=key, link_id=security.signing_link_id, sign_outgoing=True,
                               accept_unsigned=True)
    except SigningKeyError as exc:
        raise ConfigError(f"security: {exc}") from None
    log.info("MAVLink 2 signing on (key %s, link id %d)", config.fingerprint, config.link_id)
    return config


class ScaledClock:
    """Monotonic seconds times ``scale``: the companion's clock when it runs against a
    simulator that runs ``scale`` times faster than real time (``--time-scale``)."""

    #: It advances by itself (the loop may sleep while it waits for audio).
    real_time = True

    def __init__(self, scale: float):
        self.scale = float(scale)
        self._t0 = time.monotonic()

    def __call__(self) -> float:
        return (time.monotonic() - self._t0) * self.scale


def cmd_run(args) -> int:
    from companion.process.app import Companion
    from companion.process.audio import open_audio
    from companion.process.config import load_config
    from companion.estimation.table import FreeFieldTable
    from mavlink_bridge.link import open_link

    from companion.process.config import DEFAULT_CONFIG_PATH
    from companion.errors import UserError

    time_scale = getattr(args, "time_scale", 1.0)
    if not 0.01 <= time_scale <= 100.0:
        raise UserError(f"--time-scale {time_scale:g} is out of range (0.01 to 100)")
    config = load_config(args.config, cli=_cli_overrides(args))
    config_path = args.config if args.config is not None else (
        DEFAULT_CONFIG_PATH if DEFAULT_CONFIG_PATH.is_file() else None)
    _file_logging(config)
    table = FreeFieldTable.load(config.estimation.calibration)
    if table.wall_geometry is not None:
        log.info("source position from the table's wall calibration: %.3f m behind, %.3f m "
                 "beside the microphone (estimator.source_axial_m / source_lateral_m unused)",
                 *table.wall_geometry)
    channel = None if config.audio.channel < 0 else config.audio.channel

    def audio_source():
        return open_audio(config.audio.source, sample_rate_hz=config.audio.sample_rate_hz,
                          channel=channel, block_frames=config.audio.block_frames)

    audio = audio_source()
    link = recorder = None
    try:
        # A table for another sample rate is refused before the link is opened, and
        # whatever was opened is closed again when the start fails (a microphone
        # stream, the link's socket and I/O thread).
        table.check_audio(audio.sample_rate_hz)
        link = open_link(config.link.url, source_system=config.identity.start_system_id,
                         source_component=config.identity.component_id, baud=config.link.baud,
                         signing=signing_config(config.security))
        if getattr(args, "record", None):
            recorder = _session_recorder(args.record, audio, config)
        companion = Companion(config, table, audio, link, recorder=recorder,
                              reopen_audio=audio_source if config.audio.source.startswith("mic")
                              else None, config_path=config_path,
                              **({} if time_scale == 1.0 else {"clock": ScaledClock(time_scale)}))
    except BaseException:
        if recorder is not None:
            recorder.close()
        if link is not None:
            link.close()
        audio.close()
        raise

    def on_signal(signum, frame):
        log.info("signal %d: stopping", signum)
        companion.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        return companion.run(duration_s=args.duration_s)
    finally:
        stats, link_stats = companion.stats, link.stats
        log.info("%d updates: %d readings, %d keep-alives, %d silent, %d floor readings; "
                 "%d heartbeats; link: %d messages in, %d of unknown types skipped, "
                 "%d bad frames",
                 stats.updates, stats.readings_sent, stats.keepalives_sent, stats.silent_updates,
                 stats.floor_readings_sent,
                 stats.heartbeats_sent, link_stats.received, link_stats.unknown_messages,
                 link_stats.bad_frames)
        link.close()
        if companion.audio is not None:
            companion.audio.close()
        if recorder is not None:
            recorder.close()


def _session_recorder(directory, audio, config):
    """``--record DIR``: 16-bit sources (microphone, stdin) are recorded as 16-bit PCM,
    which holds their samples exactly; anything else (WAV files of any format) as
    32-bit float."""
    from companion.process.record import SessionRecorder

    kind = config.audio.source.strip().partition(":")[0]
    return SessionRecorder(directory, sample_rate_hz=audio.sample_rate_hz, config=config,
                           table_path=config.estimation.calibration,
                           sample_format="pcm16" if kind in ("mic", "stdin") else "float32")
