"""The companion under faults and load (issue #5 §2): what the earlier fault tests do
not cover yet. docs/faults.md ("Faults and what the companion does") maps every fault to
the test that proves it; this file holds the missing ones:

* **Link** (``link_run``, one scripted run): the simulated ArduCopter (``python -m
  sim``, its microphone piped into the companion's stdin) reaches the companion through
  a :class:`~relay.LossyRelay`, with a :class:`~test_companion_run.Tap` between the sim
  and the relay that timestamps what the autopilot receives. A ground station
  (system 255) talks to the companion's port before anything else does (and hears
  everything the companion sends); 1 MB of junk hits the companion's port; a second
  autopilot (system 2, disarmed, 90 % throttle) joins; then 20 % of the datagrams are
  lost both ways for a while, then the relay drops everything (the peer is gone) for
  longer than the autopilot timeout, and comes back.
* **Audio that cannot be measured** (``audio_run``): digital silence, clipping and a DC
  offset in the microphone stream of a running companion, against a fake autopilot;
  and, in process on a driven clock, a clipped bang now and then.
* **Files**: start errors leave the configuration, the table, the log and the
  recording directory as they were.
* **Soak** (short version of ``benchmarks/bench_soak.py``): 40 s of simulated flight at
  10x with ``--time-scale 10``: every update made, memory flat, no traceback.

Every process has a timeout and is stopped in teardown; ports are ephemeral, on
127.0.0.1.
"""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from relay import LossyRelay
from autopilot import FakeAutopilot
from test_companion_run import (FS_HZ, ROOT, START_TIMEOUT_S, AudioFeeder, Proc, Tap, _env,
                                free_udp_port, in_range, wait_for)

from mavlink_bridge import messages as mm
from sim.acoustics import render_recording

WALL_M = 0.4
#: The estimator's update rate at 44.1 kHz (one update per 1024 samples), Hz.
UPDATE_RATE_HZ = FS_HZ / 1024
#: Seeds of this file's simulations (other test files use others).
SEED = 95000
#: [link] autopilot_timeout_s of this file's link run: 5 s, not the default 3 s. With 20 %
#: of the datagrams lost for 8 s, three heartbeats in a row are lost in about one run in
#: twenty ("autopilot lost", a second of no readings): that is the timeout doing its job,
#: not what the loss test is about (losing the autopilot is the pause's test).
AUTOPILOT_TIMEOUT_S = 5.0
#: ArduPilot reports a DISTANCE_SENSOR sensor unhealthy after this long without one, s.
ARDUPILOT_TIMEOUT_S = 0.5


def readings(rows, since_s=-np.inf, until_s=np.inf):
    """``(t_s, DISTANCE_SENSOR)`` rows with a measured distance in [since, until)."""
    return [(t, ds) for t, ds in rows if since_s <= t < until_s and in_range(ds)]


def texts_of(rows) -> list[str]:
    return [m.text for _, m, *_ in rows]


class Gcs(FakeAutopilot):
    """A ground station (255/190): GCS heartbeats at 1 Hz, nothing else; records all
    it hears (the companion's ``udpin`` answers every peer it heard from)."""

    def __init__(self, port: int):
        super().__init__(port, system_id=255, send_vfr=False)
        self.link.set_source(255, 190)

    def heartbeat(self) -> mm.Heartbeat:
        return mm.Heartbeat(mm.MAV_TYPE_GCS, mm.MAV_AUTOPILOT_INVALID, 0, 0, mm.MAV_STATE_ACTIVE)


# ============================================================================ link


def send_junk(port: int, n_bytes: int, seed: int) -> int:
    """Random datagrams (4 in 5) and truncated frames with junk after them (1 in 5) to
    127.0.0.1:``port``, ``n_bytes`` in all; returns the number of datagrams."""
    import socket

    from mavlink_bridge.codec import Encoder

    rng = np.random.default_rng(seed)
    encoder = Encoder(99, 1)
    frames = [encoder.encode(m) for m in (
        mm.Heartbeat(mm.MAV_TYPE_QUADROTOR, mm.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3),
        mm.VfrHud(0.0, 0.0, 0, 90, 0.0, 0.0), mm.DistanceSensor(1, 5, 150, 20, 1, 0, 0, 1))]
    sent = datagrams = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
        while sent < n_bytes:
            if rng.random() < 0.2:
                frame = frames[rng.integers(len(frames))]
                data = frame[: rng.integers(1, len(frame))] + rng.bytes(int(rng.integers(0, 64)))
            else:
                data = rng.bytes(int(rng.integers(1, 4096)))
            junk.sendto(data, ("127.0.0.1", port))
            sent, datagrams = sent + len(data), datagrams + 1
            if datagrams % 20 == 0:
                time.sleep(0.005)             # a busy device, not a flood the kernel drops
    return datagrams


class LinkRun:
    """What ``link_run`` saw; times are ``time.monotonic()`` of this process."""


@pytest.fixture(scope="module")
def link_run(table_44k_path, tmp_path_factory):
    run = LinkRun()
    tmp = tmp_path_factory.mktemp("link_run")
    report = tmp / "sim.json"
    port = free_udp_port()
    relay = LossyRelay(forward_to=("127.0.0.1", port), loss=0.0, seed=SEED).start()
    tap = Tap(relay.address[1])
    gcs = Gcs(port)
    gcs.start()                                   # heard first, before any autopilot
    intruder = FakeAutopilot(port, system_id=2, armed=False, throttle_pct=90)
    sim = Proc([sys.executable, "-m", "sim", "--link", f"udpout:127.0.0.1:{tap.port}",
                "--audio-out", "-", "-q", "--arm", "--wall-m", str(WALL_M), "--duration", "90",
                "--report", str(report), "--seed", str(SEED + 1)], tmp / "sim.stderr",
               stdout=subprocess.PIPE)
    config = tmp / "companion.toml"
    config.write_text(f"[link]\nautopilot_timeout_s = {AUTOPILOT_TIMEOUT_S}\n")
    comp = Proc([sys.executable, "-m", "companion", "run", "--link", f"udpin:127.0.0.1:{port}",
                 "--audio", "stdin", "--calibration", str(table_44k_path),
                 "--config", str(config)], tmp / "comp.stderr", stdin=sim.proc.stdout)
    sim.proc.stdout.close()                       # the companion holds the pipe now
    sim.proc.stdout = None
    run.tap, run.gcs, run.intruder, run.relay, run.comp = tap, gcs, intruder, relay, comp
    try:
        first = wait_for(lambda: readings(tap.distance_sensors()), START_TIMEOUT_S)
        assert first, comp.stderr()
        run.t_first = first[0][0]
        time.sleep(1.0)
        # A rogue device on the companion's port: 1 MB of junk and truncated frames.
        run.t_junk = time.monotonic()
        run.junk_datagrams = send_junk(port, 1 << 20, SEED + 2)
        run.t_junk_end = time.monotonic()
        time.sleep(1.0)
        # Another autopilot joins the link, disarmed, at 90 % throttle.
        run.t_intruder = time.monotonic()
        intruder.start()
        time.sleep(2.0)
        # 20 % of the datagrams lost, both ways.
        run.t_loss, run.stats_loss_start = time.monotonic(), relay.stats
        run.lost_before_loss = comp.stderr().count("autopilot lost")
        relay.loss = 0.2
        time.sleep(8.0)
        relay.loss = 0.0
        run.t_loss_end, run.stats_loss_end = time.monotonic(), relay.stats
        run.lost_during_loss = comp.stderr().count("autopilot lost") - run.lost_before_loss
        time.sleep(1.0)
        # The peer disappears for longer than the autopilot timeout, then comes back.
        run.t_pause = time.monotonic()
        relay.pause()
        run.lost_seen = comp.wait_log("autopilot lost", AUTOPILOT_TIMEOUT_S + 2.0,
                                      count=run.lost_before_loss + run.lost_during_loss + 1)
        time.sleep(max(0.0, run.t_pause + AUTOPILOT_TIMEOUT_S + 1.5 - time.monotonic()))
        run.t_resume = time.monotonic()
        relay.resume()
        back = wait_for(lambda: readings(tap.distance_sensors(run.t_resume)), 8.0)
        run.t_back = back[0][0] if back else None
        time.sleep(1.5)
        run.alive = comp.proc.poll() is None
        run.t_end = time.monotonic()
        run.sim_exit = sim.terminate()            # report written; the audio pipe closes
        run.comp_exit = comp.proc.wait(10.0)      # end of its stdin: a clean stop
        run.stderr = comp.stderr()
        run.report = json.loads(report.read_text())
        run.ds = tap.distance_sensors()
        yield run
    finally:
        comp.stop()
        sim.stop()
        for p in (gcs, intruder):
            if p.ident is not None:
                p.close()
            else:
                p.link.close()
        tap.close()
        relay.stop()


def test_peer_gone_and_back_through_the_relay(link_run):
    """The relay drops everything for AUTOPILOT_TIMEOUT_S + 1.5 s: the companion says
    the throttle is stale (heartbeat CRITICAL), then loses the autopilot; when the peer
    is back it says so and the readings resume, in the same process."""
    run = link_run
    assert run.lost_seen, run.stderr[-3000:]
    gcs = run.gcs
    # What the companion sent meanwhile, as the ground station heard it.
    quiet = [ds for _, ds, *_ in gcs.received(mm.DistanceSensor, run.t_pause + 0.7, run.t_resume)]
    assert quiet == []                                     # no throttle: no readings
    # CRITICAL from the stale throttle (0.5 s) until the autopilot counts as lost (3 s
    # after its last heartbeat; then there is no vehicle to measure for).
    last_hb = [r[0] for r in run.tap.rows("sim", mm.Heartbeat) if r[0] < run.t_pause][-1]
    beats = [hb.system_status for _, hb, *_ in gcs.received(
        mm.Heartbeat, run.t_pause + 0.6, last_hb + AUTOPILOT_TIMEOUT_S - 0.05)]
    assert beats and set(beats) == {mm.MAV_STATE_CRITICAL}, beats
    stale = [m for _, m, *_ in gcs.received(mm.StatusText, run.t_pause, run.t_resume)
             if "throttle" in m.text]
    assert stale and stale[0].severity <= mm.MAV_SEVERITY_WARNING
    assert stale[0].text == "ACW: throttle unknown or stale: no readings", stale[0].text
    back = [t for t, m, *_ in gcs.received(mm.StatusText, run.t_resume)
            if m.text == "ACW: autopilot back"]
    assert back, texts_of(gcs.received(mm.StatusText, run.t_resume))
    # The autopilot sees readings again, at the wall, soon after the peer is back.
    assert run.t_back is not None and run.t_back - run.t_resume < 4.0, run.stderr[-3000:]
    print(f"\npeer gone {run.t_resume - run.t_pause:.1f} s: readings at the autopilot again "
          f"{run.t_back - run.t_resume:.2f} s after it came back")
    after = readings(run.ds, run.t_back)
    assert len(after) >= 20
    assert all(abs(ds.current_distance_cm - 100 * WALL_M) <= 1 for _, ds in after)
    # ArduPilot's side: one staleness episode (the pause), over once the peer is back.
    episodes = run.report["distance_sensor"]["sensors"][0]["staleness_episodes"]
    assert len(episodes) == 1, episodes
    assert episodes[0]["recovered_at_s"] is not None
    assert AUTOPILOT_TIMEOUT_S < episodes[0]["recovered_at_s"] - episodes[0]["last_reading_s"] < 10
    # Nothing crashed: the same process ran to the end and stopped cleanly.
    assert run.alive and run.comp_exit == 0 and run.sim_exit == 0, run.stderr[-3000:]
    assert "Traceback" not in run.stderr and "internal error" not in run.stderr


def test_twenty_percent_loss_keeps_the_readings_flowing(link_run):
    """20 % of the datagrams lost both ways for 8 s: the companion keeps measuring and
    sending at its full rate (the ground station hears everything it sends, directly),
    the autopilot gets about 80 % of the readings and never goes 500 ms without one."""
    run = link_run
    s0, s1 = run.stats_loss_start.to_client, run.stats_loss_end.to_client
    dropped = (s1.dropped - s0.dropped) / (s1.received - s0.received)
    window = (run.t_loss + 0.2, run.t_loss_end)
    sent = [t for t, ds, *_ in run.gcs.received(mm.DistanceSensor, *window) if in_range(ds)]
    got = [t for t, _ in readings(run.ds, *window)]
    sent_hz = (len(sent) - 1) / (sent[-1] - sent[0])
    got_hz = (len(got) - 1) / (got[-1] - got[0])
    gap_s = max(np.diff(got))
    print(f"\n20 % loss: the companion sent {sent_hz:.1f} Hz, the autopilot got {got_hz:.1f} Hz "
          f"({len(got) / len(sent):.0%} of the readings; the relay dropped {dropped:.1%} of "
          f"all the companion's datagrams), longest gap {1000 * gap_s:.0f} ms; 'autopilot "
          f"lost' {run.lost_during_loss} x")
    assert sent_hz > 0.95 * UPDATE_RATE_HZ, sent_hz               # it keeps publishing
    # 80 % is the expectation; 70 % is 4 standard deviations below it (~340 readings).
    assert len(got) >= 0.70 * len(sent) and got_hz >= 20.0, (len(got), len(sent))
    assert gap_s < ARDUPILOT_TIMEOUT_S, gap_s
    assert all(abs(ds.current_distance_cm - 100 * WALL_M) <= 1
               for _, ds in readings(run.ds, *window))


def test_a_ground_station_and_a_second_autopilot_are_ignored(link_run):
    """The GCS (heard before the autopilot) and system 2 (disarmed, 90 % throttle, heard
    later) change nothing: the companion keeps system 1, never sends a keep-alive (it
    would, following a disarmed vehicle), and measures at the sim's throttle (90 % lies
    outside the table: following it would give no readings)."""
    run = link_run
    ids = {(r[3], r[4]) for r in run.tap.rows("companion")} | \
        {(s, c) for _, _, s, c in run.gcs.received()}
    assert ids == {(1, mm.MAV_COMP_ID_ONBOARD_COMPUTER)}, ids
    requests = [m for _, m, *_ in run.gcs.received(mm.CommandLong)] + \
        [r[2] for r in run.tap.rows("companion", mm.CommandLong)]
    assert requests and {(m.target_system, m.target_component) for m in requests} == {(1, 1)}
    assert all(in_range(ds) for _, ds in run.ds), [ds for _, ds in run.ds if not in_range(ds)][:3]
    after = [t for t, _ in readings(run.ds, run.t_intruder + 0.5, run.t_loss)]
    assert len(after) >= 20 * (run.t_loss - run.t_intruder - 0.5)
    assert max(np.diff(after)) < ARDUPILOT_TIMEOUT_S
    assert run.intruder.received(mm.Heartbeat)             # it was on the link all along
    assert not [m for _, m, *_ in run.intruder.received(mm.CommandLong) if m.target_system == 2]


# ======================================================================= audio


#: The microphone stream of ``audio_run``: (name, seconds, what is in it).
AUDIO_SEGMENTS = (
    ("wall", 2.5),            # measuring
    ("silence", 2.0),         # digital silence: a muted or dead microphone
    ("wall again", 2.5),
    ("clipped", 2.0),         # the same sound 40x too loud, clipped at full scale
    ("wall + DC", 3.0),       # a DC offset of 0.25 full scale on the wall's sound
    ("no wall + DC", 2.0),    # free field with the same offset: nothing to find
    ("DC only", 1.5),         # a constant: digital silence at an offset
)
DC_OFFSET = 0.25
#: After a change of what is heard, the estimator's 0.5 s window still holds the old sound.
WINDOW_S = 0.5


class AudioRun:
    """What ``audio_run`` saw: ``bounds[name] = (start, end)`` of each segment as fed
    (``time.monotonic()``), the fake autopilot's receptions."""


@pytest.fixture(scope="module")
def audio_run(table_44k_path, tmp_path_factory):
    n = {name: int(s * FS_HZ) for name, s in AUDIO_SEGMENTS}
    wall = render_recording(FS_HZ, 9.0, 0.5, WALL_M, seed=SEED + 10)
    free = render_recording(FS_HZ, n["no wall + DC"] / FS_HZ, 0.5, None, seed=SEED + 11)
    i = np.cumsum([0, n["wall"], n["wall again"], n["wall + DC"]])
    parts = {"wall": wall[i[0]:i[1]], "silence": np.zeros(n["silence"]),
             "wall again": wall[i[1]:i[2]],
             "clipped": np.clip(40.0 * wall[i[2]:i[2] + n["clipped"]], -1.0, 1.0),
             "wall + DC": wall[i[2]:i[3]] + DC_OFFSET, "no wall + DC": free + DC_OFFSET,
             "DC only": np.full(n["DC only"], DC_OFFSET)}
    x = np.concatenate([parts[name] for name, _ in AUDIO_SEGMENTS])
    run = AudioRun()
    port = free_udp_port()
    ap = FakeAutopilot(port, system_id=1)
    comp = Proc([sys.executable, "-m", "companion", "run", "--link", f"udpin:127.0.0.1:{port}",
                 "--audio", "stdin", "--calibration", str(table_44k_path)],
                tmp_path_factory.mktemp("audio_run") / "comp.stderr", stdin=subprocess.PIPE)
    ap.start()
    feeder = None
    try:
        assert comp.wait_log("running:", START_TIMEOUT_S), comp.stderr()
        t0 = time.monotonic()
        feeder = AudioFeeder(comp.proc.stdin, x)
        edges = t0 + np.cumsum([0.0] + [s for _, s in AUDIO_SEGMENTS])
        run.bounds = {name: (a, b) for (name, _), a, b in zip(AUDIO_SEGMENTS, edges, edges[1:])}
        feeder.join(x.size / FS_HZ + 10.0)
        time.sleep(0.3)
        comp.proc.stdin.close()                   # the end of the audio ends the run
        run.exit_code = comp.proc.wait(10.0)
        run.ap, run.stderr = ap, comp.stderr()
        yield run
    finally:
        if feeder is not None:
            feeder.close()
        comp.stop()
        ap.close()


def _segment(run, name, kind, after_start_s=0.0, before_end_s=0.0):
    a, b = run.bounds[name]
    return [m for _, m, *_ in run.ap.received(kind, a + after_start_s, b - before_end_s)]


def test_never_a_made_up_distance_whatever_the_audio(audio_run):
    run = audio_run
    assert run.exit_code == 0, run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    every = [ds for _, ds, *_ in run.ap.received(mm.DistanceSensor)]
    assert len(every) > 100
    assert all(in_range(ds) and abs(ds.current_distance_cm - 100 * WALL_M) <= 1 for ds in every)
    # Measured where there is a wall to measure, the offset notwithstanding ...
    for name in ("wall", "wall again", "wall + DC"):
        assert len(_segment(run, name, mm.DistanceSensor, after_start_s=1.5)) >= 20, name
    # ... and nothing where there is none, or nothing usable.
    for name in ("silence", "clipped", "DC only"):
        assert _segment(run, name, mm.DistanceSensor, after_start_s=0.1) == [], name
    assert _segment(run, "no wall + DC", mm.DistanceSensor, after_start_s=WINDOW_S + 0.3) == []


@pytest.mark.parametrize("name, says", [("silence", "digital silence"), ("clipped", "clipped"),
                                        ("DC only", "digital silence")])
def test_unusable_audio_is_a_fault_said_in_statustext_and_heartbeat(audio_run, name, says):
    run = audio_run
    # The feeder writes each 1024-frame block at the time of its first sample: the
    # companion may hear a change up to a block (23 ms) before the segment's start.
    texts = _segment(run, name, mm.StatusText, after_start_s=-0.1, before_end_s=-0.2)
    warned = [m for m in texts if says in m.text and m.severity <= mm.MAV_SEVERITY_WARNING]
    assert warned, [m.text for m in texts]
    beats = [hb.system_status for hb in _segment(run, name, mm.Heartbeat, after_start_s=0.2)]
    assert beats and set(beats) == {mm.MAV_STATE_CRITICAL}, (name, beats)


def test_the_fault_clears_when_the_audio_is_usable_again(audio_run):
    run = audio_run
    for name in ("wall again", "wall + DC"):
        texts = [m.text for m in _segment(run, name, mm.StatusText)]
        assert "ACW: audio usable again" in texts, (name, texts)
        beats = [hb.system_status for hb in _segment(run, name, mm.Heartbeat, after_start_s=1.5)]
        assert beats and set(beats) == {mm.MAV_STATE_ACTIVE}, (name, beats)
    # No wall (with an offset) is not a fault: the sensor is fine, there is nothing to see.
    # Up to the segment's last 0.1 s: the feeder writes each block at the time of its
    # first sample, so the next segment's digital silence may be heard (and beaten as
    # CRITICAL) up to a block before this one ends. Without the margin this failed 1 in
    # 7 runs, the companion saying "digital silence" 1.98 s into this 2 s segment.
    beats = [hb.system_status
             for hb in _segment(run, "no wall + DC", mm.Heartbeat, before_end_s=0.1)]
    said = [(round(t - run.bounds["no wall + DC"][0], 2), m.text)
            for t, m, *_ in run.ap.received(mm.StatusText, *run.bounds["no wall + DC"])]
    assert beats and set(beats) == {mm.MAV_STATE_ACTIVE}, (beats, said)


def drive_companion(table, source) -> list:
    """The companion loop in process on a driven clock (one audio block per step) and a
    ``sim://`` link, against an armed autopilot (heartbeat 1 Hz, VFR_HUD 50 % at 20 Hz);
    returns ``(t_s, message)`` of everything the autopilot heard, until the source's
    audio is all read."""
    from companion.process.app import Companion
    from companion.process.config import CompanionConfig, merge
    from mavlink_bridge import open_link

    name = f"sim://driven-{time.monotonic_ns()}"
    now = [0.0]
    cfg = merge(CompanionConfig(), {"link": {"url": name}, "audio": {"source": "stdin"}})
    comp_link = open_link(name, source_system=1, source_component=191)
    ap = open_link(name, source_system=1, source_component=1)
    comp = Companion(cfg, table, source, comp_link, clock=lambda: now[0])
    heard, next_hb, next_hud = [], 0.0, 0.0
    try:
        while comp.stats.audio_frames < source.n_frames:
            if now[0] >= next_hb:
                ap.send(mm.Heartbeat(mm.MAV_TYPE_QUADROTOR, mm.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                     mm.MAV_MODE_FLAG_SAFETY_ARMED, 0, mm.MAV_STATE_ACTIVE))
                next_hb += 1.0
            if now[0] >= next_hud:
                ap.send(mm.VfrHud(0.0, 0.0, 0, 50, 0.0, 0.0))
                next_hud += 0.05
            comp.step()
            now[0] += 1024 / FS_HZ
            while (rx := ap.recv(timeout_s=0)) is not None:
                heard.append((now[0], rx.message))
    finally:
        comp_link.close()
        ap.close()
    return heard


#: The rate limit of the "audio overflow" and unusable-audio STATUSTEXTs
#: (docs/faults.md: "at most every 5 s"), s.
REPORT_EVERY_S = 5.0


def test_a_bang_now_and_then_is_said_at_most_every_5_s_and_costs_no_readings(table_44k):
    """In process (the loop on a driven clock, a ``sim://`` link): a 30 ms clipped bang
    every 0.8 s for 12 s. The fault lasts while the estimator's window holds the bang
    (no readings could come then anyway), the warning goes out at most every 5 s, and
    between bangs the wall is measured as it is without them."""
    from companion.process.audio import ArraySource

    x = render_recording(FS_HZ, 16.0, 0.5, WALL_M, seed=SEED + 30)
    bangs_s = np.arange(3.0, 15.0, 0.8)
    banged = x.copy()
    for t in bangs_s:
        i = int(t * FS_HZ)
        banged[i:i + int(0.03 * FS_HZ)] = np.clip(40.0 * x[i:i + int(0.03 * FS_HZ)], -1.0, 1.0)

    def run(samples):
        return drive_companion(table_44k, ArraySource(samples, FS_HZ))

    clean, noisy = run(x), run(banged)
    texts = [(t, m.text) for t, m in noisy if isinstance(m, mm.StatusText)]
    said = [t for t, text in texts if text == "ACW: audio clipped: no readings"]
    assert 2 <= len(said) <= 1 + (bangs_s[-1] - bangs_s[0]) / REPORT_EVERY_S, texts
    assert min(np.diff(said)) >= REPORT_EVERY_S - 1e-6, said
    assert len([1 for _, text in texts if text == "ACW: audio usable again"]) <= len(said)
    # Readings between the bangs, once the window (0.5 s) no longer holds the last one:
    # as many as the clean run had there.
    def between(rows):
        out = []
        for t, m in rows:
            if isinstance(m, mm.DistanceSensor) and in_range(m) and bangs_s[0] < t < 15.0:
                since_s = t - bangs_s[bangs_s < t].max()
                out += [t] if 0.62 < since_s < 0.78 else []
        return out
    print(f"\nbangs every 0.8 s: {len(said)} warnings; readings between them "
          f"{len(between(noisy))} (without bangs {len(between(clean))})")
    assert len(between(noisy)) >= 0.9 * len(between(clean)) > 50
    assert all(abs(m.current_distance_cm - 100 * WALL_M) <= 1 for _, m in noisy
               if isinstance(m, mm.DistanceSensor))


def test_overflows_are_said_at_most_every_5_s_with_the_count_since_the_last(table_44k):
    """A device that overruns all the time (a block lost every 0.2 s for 14 s): one
    "audio overflow: N block(s) lost" at most every 5 s, the counts adding up to what
    the device lost, the first as soon as it happens."""
    from companion.process.audio import ArraySource

    class Overrunning(ArraySource):
        """Counts a lost block every ``every_s`` of audio read between 1 and 15 s."""

        def _status_fields(self):
            overflows, underruns, healthy, detail = super()._status_fields()
            t_s = min(self._pos / FS_HZ, 15.0)
            lost = 0 if t_s < 1.0 else int((t_s - 1.0) / 0.2) + 1
            return overflows + lost, underruns, healthy, detail

    x = render_recording(FS_HZ, 18.0, 0.5, WALL_M, seed=SEED + 31)
    heard = drive_companion(table_44k, Overrunning(x, FS_HZ))
    said = [(t, m.text, m.severity) for t, m in heard if isinstance(m, mm.StatusText)
            and "overflow" in m.text]
    times = [t for t, _, _ in said]
    counts = [int(re.fullmatch(r"ACW: audio overflow: (\d+) block\(s\) lost", text).group(1))
              for _, text, _ in said]
    assert all(severity <= mm.MAV_SEVERITY_WARNING for _, _, severity in said)
    assert times[0] < 1.1, said                           # the first at once
    assert min(np.diff(times)) >= REPORT_EVERY_S - 1e-6, said
    # 1, 6, 11 s, and the rest of the burst (it ends at 15 s) at 16 s.
    assert 3 <= len(said) <= 1 + int(np.ceil(14.0 / REPORT_EVERY_S)), said
    assert sum(counts) == int(14.0 / 0.2) + 1, counts     # every lost block, once
    # Readings went on meanwhile (the blocks the device lost are not the loop's).
    readings = [t for t, m in heard if isinstance(m, mm.DistanceSensor) and in_range(m)]
    assert len(readings) > 0.5 * 14.0 * UPDATE_RATE_HZ


# ======================================================================= files


def _table_variant(kind: str, good: Path, out: Path) -> None:
    data = good.read_bytes()
    if kind == "random bytes":
        out.write_bytes(np.random.default_rng(SEED + 20).bytes(4096))
    elif kind == "truncated":
        out.write_bytes(data[: len(data) // 3])
    elif kind == "empty":
        out.write_bytes(b"")
    else:
        with np.load(good, allow_pickle=False) as z:
            arrays = dict(z)
        if kind == "format version 2":
            meta = json.loads(str(arrays["meta"]))
            meta["format_version"] = 2
            arrays["meta"] = np.array(json.dumps(meta))
        else:                                   # an array missing
            del arrays["duties"]
        with open(out, "wb") as f:
            np.savez(f, **arrays)


FILE_ERRORS = {
    # case: (config text or bytes, table variant or None, words the one line must hold)
    "malformed TOML": ("[link\nurl = 1\n", None, ["c.toml", "not valid TOML"]),
    "TOML not UTF-8": (b"\xff\xfe[sensor]\n", None, ["c.toml", "unreadable"]),
    "unknown key": ("[sensor]\nrange_m = 2.0\n", None, ["sensor.range_m"]),
    "out of range": ("[throttle]\nstale_s = -1.0\n", None, ["throttle.stale_s"]),
    "table of random bytes": ("", "random bytes", ["table.npz", "not a calibration table"]),
    "truncated table": ("", "truncated", ["table.npz", "not a calibration table"]),
    "empty table": ("", "empty", ["table.npz", "not a calibration table"]),
    "table of another format": ("", "format version 2", ["table.npz", "format version 2"]),
    "table without its duties": ("", "an array missing", ["table.npz", "duties"]),
}


def _fingerprint(path: Path) -> tuple[str, int]:
    return hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns


@pytest.mark.parametrize("case", list(FILE_ERRORS))
def test_file_errors_are_one_line_exit_2_and_overwrite_nothing(case, table_44k_path, tmp_path):
    """The configuration, the table, an existing log file and the (empty) recording
    directory are as they were after a start error."""
    config, variant, words = FILE_ERRORS[case]
    cfg, table, log, rec = (tmp_path / "c.toml", tmp_path / "table.npz", tmp_path / "run.log",
                            tmp_path / "rec")
    (cfg.write_bytes if isinstance(config, bytes) else cfg.write_text)(config)
    if variant is None:
        table.write_bytes(table_44k_path.read_bytes())
    else:
        _table_variant(variant, table_44k_path, table)
    log.write_text("an earlier run's log\n")
    rec.mkdir()
    before = {p: _fingerprint(p) for p in (cfg, table)}
    old_log = log.read_bytes()
    argv = [sys.executable, "-m", "companion", "run", "--config", str(cfg), "--calibration",
            str(table), "--link", f"udpin:127.0.0.1:{free_udp_port()}", "--audio", "null",
            "--log-file", str(log), "--record", str(rec)]
    p = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=30,
                       env=_env(), stdin=subprocess.DEVNULL)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("companion: error: "), p.stderr
    for word in words:
        assert word in lines[0], lines[0]
    assert {q: _fingerprint(q) for q in (cfg, table)} == before
    assert log.read_bytes().startswith(old_log)          # appended to at most
    assert list(rec.iterdir()) == []
    assert sorted(q.name for q in tmp_path.iterdir()) == ["c.toml", "rec", "run.log", "table.npz"]


# ======================================================================== soak


def _bench_soak():
    import importlib.util

    path = ROOT / "benchmarks" / "bench_soak.py"
    spec = importlib.util.spec_from_file_location("bench_soak", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_soak"] = module            # its dataclasses look it up there
    spec.loader.exec_module(module)
    return module


#: The short soak: simulated seconds at SOAK_SPEED (the benchmark runs an hour).
SOAK_SIM_S = 40.0
SOAK_SPEED = 10.0


def test_soak_40_simulated_seconds_at_10x(table_22k_single_path, tmp_path):
    """40 s of flight at 10x (22.05 kHz) through the real processes: every update
    the audio allows is made, no exception, memory flat, a clean stop at the end of
    the audio. The audio goes through a pipe, which holds the simulator up when the
    companion is late: no update is lost that way, so this is no real-time check (and
    a pipe cannot overflow). (Timing faults at 10x on a loaded machine, such as a late
    heartbeat, are the machine's, not the companion's: the benchmark reports them, the
    test does not assert them.)"""
    bench = _bench_soak()
    r = bench.run_soak(table_22k_single_path, sim_s=SOAK_SIM_S, speed=SOAK_SPEED,
                       sample_rate_hz=22050, workdir=tmp_path, sample_every_s=0.5, warmup_s=2.5)
    log = (tmp_path / "companion.stderr").read_text(errors="replace")
    assert r.companion_exit == 0 and r.sim_exit == 0, log[-3000:]
    assert r.audio_samples == int(SOAK_SIM_S * 22050)
    assert r.updates is not None and r.missed_updates == 0, (r.expected_updates, r.updates)
    assert r.tracebacks == 0, log[-3000:]
    assert r.readings_received > 0.5 * r.expected_updates, r.final_line
    first, last, peak = r.rss_first_last_peak_mb
    print(f"\nsoak {SOAK_SIM_S:g} s at {SOAK_SPEED:g}x in {r.wall_s:.1f} s: {r.final_line}; RSS "
          f"{first:.1f} / {last:.1f} / {peak:.1f} MB; {r.staleness_episodes} staleness episodes, "
          f"warnings while flying {r.mid_run}")
    assert len(r.rss_mb) >= 4
    assert last <= first + 5.0, r.rss_mb


def test_junk_on_the_companion_port_is_counted_and_changes_nothing(link_run):
    run = link_run
    during = [t for t, _ in readings(run.ds, run.t_junk, run.t_junk_end + 0.5)]
    # On a failure, what the companion said (this failed once in CI, the readings
    # stopping for about 1 s after the junk, and never again by hand).
    said = f"{len(during)} readings at {np.round(np.array(during) - run.t_junk, 2)} s " \
           f"from the junk on (it took {run.t_junk_end - run.t_junk:.2f} s); the " \
           f"companion's log:\n{run.stderr[-3000:]}"
    assert len(during) >= 20 * (run.t_junk_end + 0.5 - run.t_junk), said
    assert max(np.diff(during)) < 0.25, said
    # The final line counts the bad frames: at least one per junk datagram that reached it.
    m = re.search(r"link: (\d+) messages in, \d+ of unknown types skipped, (\d+) bad frames",
                  run.stderr)
    assert m, run.stderr[-500:]
    print(f"\njunk: {run.junk_datagrams} datagrams in {run.t_junk_end - run.t_junk:.2f} s; the "
          f"companion counted {m.group(2)} bad frames, {m.group(1)} messages")
    assert int(m.group(2)) >= 0.9 * run.junk_datagrams


def test_what_the_autopilot_said_during_the_audio_wait_is_heard_before_the_wall_hold(table_44k):
    """A heartbeat with another mode that arrives while the companion waits for its
    audio block reaches the vehicle state before that step's wall-hold decision (a
    setpoint after the pilot's LOITER is one too many)."""
    from companion.process.app import Companion
    from companion.process.audio import ArraySource
    from companion.process.config import CompanionConfig, merge
    from mavlink_bridge import open_link

    name = f"sim://mode-{time.monotonic_ns()}"
    cfg = merge(CompanionConfig(), {"link": {"url": name}, "audio": {"source": "stdin"}})
    comp_link = open_link(name, source_system=1, source_component=191)
    ap = open_link(name, source_system=1, source_component=1)
    now = [0.0]

    def heartbeat(mode):
        ap.send(mm.Heartbeat(mm.MAV_TYPE_QUADROTOR, mm.MAV_AUTOPILOT_ARDUPILOTMEGA,
                             mm.MAV_MODE_FLAG_SAFETY_ARMED | mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                             mode, mm.MAV_STATE_ACTIVE))

    class SaysLoiterWhileRead(ArraySource):
        send_loiter = False

        def read(self, n_frames, timeout_s=None):
            if self.send_loiter:
                heartbeat(5)                        # LOITER, while the audio is awaited
                time.sleep(0.05)                    # (it arrives before the block does)
                self.send_loiter = False
            return super().read(n_frames, timeout_s)

    source = SaysLoiterWhileRead(render_recording(FS_HZ, 2.0, 0.5, WALL_M, seed=SEED + 40), FS_HZ)
    comp = Companion(cfg, table_44k, source, comp_link, clock=lambda: now[0])
    modes = []
    wall_hold = comp._wall_hold
    comp._wall_hold = lambda t_s: (modes.append(comp.vehicle.custom_mode), wall_hold(t_s))
    try:
        heartbeat(4)                                # GUIDED
        time.sleep(0.05)
        for i in range(20):
            source.send_loiter = i == 10
            comp.step()
            now[0] += 1024 / FS_HZ
    finally:
        comp_link.close()
        ap.close()
    assert modes[:10] == [4] * 10
    assert modes[10:] == [5] * 10                   # the step that waited already knew
