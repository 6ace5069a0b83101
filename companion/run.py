"""``companion run``: configuration, audio and link opened, the loop started.

Exit status: 0 after a clean stop (SIGINT/SIGTERM, ``--duration-s``, end of a WAV or
of stdin), 2 for a user error at start (configuration, table, audio device, link
URL), 1 for anything else.
"""

from __future__ import annotations

import logging
import logging.handlers
import signal

log = logging.getLogger("companion")


def _cli_overrides(args) -> dict:
    o = {
        "link": {"url": args.link, "baud": args.baud},
        "audio": {"source": args.audio, "sample_rate_hz": args.sample_rate},
        "identity": {"system_id": args.system_id},
        "sensor": {"orientation": args.orientation},
        "estimation": {"calibration": args.calibration, "method": args.method},
        "logging": {"file": args.log_file},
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


def cmd_run(args) -> int:
    from companion.app import Companion
    from companion.audio import open_audio
    from companion.config import load_config
    from companion.table import FreeFieldTable
    from mavlink_bridge.link import open_link

    config = load_config(args.config, cli=_cli_overrides(args))
    _file_logging(config)
    table = FreeFieldTable.load(config.estimation.calibration)
    channel = None if config.audio.channel < 0 else config.audio.channel

    def audio_source():
        return open_audio(config.audio.source, sample_rate_hz=config.audio.sample_rate_hz,
                          channel=channel, block_frames=config.audio.block_frames)

    audio = audio_source()
    link = None
    try:
        # A table for another sample rate is refused before the link is opened, and
        # whatever was opened is closed again when the start fails (a microphone
        # stream, the link's socket and I/O thread).
        table.check_audio(audio.sample_rate_hz)
        link = open_link(config.link.url, source_system=config.identity.system_id or 1,
                         source_component=config.identity.component_id, baud=config.link.baud)
        companion = Companion(config, table, audio, link,
                              reopen_audio=audio_source if config.audio.source.startswith("mic")
                              else None)
    except BaseException:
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
        stats = companion.stats
        log.info("%d updates: %d readings, %d keep-alives, %d silent; %d heartbeats",
                 stats.updates, stats.readings_sent, stats.keepalives_sent,
                 stats.silent_updates, stats.heartbeats_sent)
        link.close()
        if companion.audio is not None:
            companion.audio.close()
