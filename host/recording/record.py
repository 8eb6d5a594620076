# SPDX-License-Identifier: MIT
"""Recordings of the host's input, and replaying them through the same pipeline.

A recording is a folder::

    packets.bclog   every datagram the receiver got, raw, with its arrival time and source, and a
                    tick for every poll between datagrams (byte format: `hal.packetlog`)
    rig.toml        the rig (hal.calibration.Rig, anipose TOML)
    host.toml       the host settings: `PipelineConfig` with its fusion, IK and receiver tables, the
                    camera ids and the clock offsets the receiver started with (below)

Recording (`Recorder`, a `host.receiver.ReceiverTap`): the receiver hands the tap each raw
datagram before decoding it (so malformed datagrams are replayed as malformed) and each poll of
its assembler; the tap only appends to a bounded in-memory buffer, and a thread writes it out
every `flush_interval_s` (0.5 s) and fsyncs, so the real-time loop never waits on the disk and a
crash loses at most the last half second (plus one write).

Replay (`replay`): a `LogReplay` stands in for the receiver in `host.loop.run`. It feeds a real
`Receiver` (a link that is never read) the records in order, each at its logged time on a
`FakeClock`: datagrams to `Receiver.handle`, ticks to `Receiver.poll`. The assembler therefore
sees the same calls with the same times as it did live, emits the same groups for the same
reasons, and the same `Pipeline` turns them into the same poses, bit for bit. What differs is
only what the live clock added afterwards: a replayed pose's ``t_fused_ns`` and ``t_solved_ns``
are the time of the record that emitted its group (so its "latency" is capture → arrival or
deadline, without processing time). ``rate="max"`` runs as fast as it can; ``"realtime"`` paces
the records by their logged times.

``host.toml``::

    recording_format = 1
    blobcap = "0.1.0"
    created = "2025-01-01T12:00:00Z"
    camera_ids = [0, 1, 2, 3]
    clock_offsets_ns = [0, 0, 0, 0]   # constant offsets the receiver started with (clock sync
                                      # models travel in the log's sync requests)
    [host]                # PipelineConfig's fields; `none` lists the ones that were None
    height_m = 1.75
    ...
    [host.fusion]         # FusionConfig
    method = "lsq"
    ...
    [host.ik]             # IKConfig
    [host.receiver]       # ReceiverConfig: fps, deadline_ms, ...
    [clock.0]             # written when the recording ends: each camera's clock sync as last
    synced = true         # heard (offset_ns host − edge, uncertainty_ns, rtt_ns, drift_ppm,
    offset_ns = -3600000012345   # samples, sync_requests), for people; a replay recomputes it

Floats are written with ``repr`` (`hal.tomlw`), so they read back bit-identical.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hal
from hal import tomlw
from hal.calibration import Rig
from hal.clock import Clock, FakeClock, SystemClock
from hal.config import from_table, to_table
from hal.errors import ConfigError
from host.loop import PipelineConfig, LoopStats, Pipeline, PoseFrame, run
from hal.packetlog import Datagram, PacketLog, PacketLogWriter, read_log
from host.receiver import Group, Receiver, ReceiverStats

__all__ = ["LOG_NAME", "RIG_NAME", "SETTINGS_NAME", "RATES", "Recorder", "recording", "Recording", "LogReplay",
           "ReplayResult", "replay", "settings_dict", "host_config_from", "NoLink"]

logger = logging.getLogger(__name__)

LOG_NAME = "packets.bclog"
RIG_NAME = "rig.toml"
SETTINGS_NAME = "host.toml"
RECORDING_FORMAT = 1
RATES = ("max", "realtime")


# -- the settings file ----------------------------------------------------------------------------


def settings_dict(config: PipelineConfig, camera_ids: Sequence[int], offsets_ns: Sequence[int] | None = None
                  ) -> dict[str, Any]:
    """What ``host.toml`` holds (module docstring)."""
    offsets = list(offsets_ns) if offsets_ns is not None else [0] * len(camera_ids)
    return {"recording_format": RECORDING_FORMAT, "blobcap": hal.__version__,
            "created": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z"),
            "camera_ids": [int(c) for c in camera_ids], "clock_offsets_ns": [int(o) for o in offsets],
            "host": to_table(config)}


def host_config_from(table: Mapping[str, Any], where: str = "host settings") -> PipelineConfig:
    """The `PipelineConfig` of a ``[host]`` table (inverse of `settings_dict`'s). Raises ConfigError."""
    return from_table(PipelineConfig, table, where, path="host")


# -- recording ------------------------------------------------------------------------------------


class Recorder:
    """A receiver tap that logs every datagram and poll into `directory` (module docstring).

    Use `create` (writes rig.toml and host.toml, opens the log, starts the flush thread) and
    `close`, or the `recording` context manager. `datagram` and `tick` never raise and never do
    I/O: a failing disk stops the recording (logged), not the capture.
    """

    def __init__(self, directory: Path, writer: PacketLogWriter, clock: Clock, poll_s: float = 0.05) -> None:
        self.directory = directory
        self.writer = writer
        self.clock = clock
        self.datagrams = 0
        self.ticks = 0
        self._poll_s = poll_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def create(cls, directory: str | Path, rig: Rig, config: PipelineConfig, *, clock: Clock,
               camera_ids: Sequence[int] | None = None, offsets_ns: Sequence[int] | None = None,
               flush_interval_s: float = 0.5, fsync: bool = True) -> "Recorder":
        """Start a recording in `directory` (created; it must not already hold one)."""
        d = Path(directory)
        log_path = d / LOG_NAME
        ids = list(camera_ids) if camera_ids is not None else list(range(len(rig)))
        try:
            d.mkdir(parents=True, exist_ok=True)
            if log_path.exists():
                raise ConfigError(f"recording folder {d}: it already holds a recording ({LOG_NAME}); "
                                  "choose a new folder")
            rig.dump(d / RIG_NAME)
            (d / SETTINGS_NAME).write_text(tomlw.dumps(settings_dict(config, ids, offsets_ns)), encoding="utf-8")
            stream = open(log_path, "xb")
        except OSError as exc:
            raise ConfigError(f"recording folder {d}: cannot write there ({exc.strerror or exc})") from exc
        writer = PacketLogWriter(stream, clock.now_ns(), time.time_ns(),
                                 flush_interval_ns=round(flush_interval_s * 1e9), fsync=fsync)
        recorder = cls(d, writer, clock)
        recorder.start()
        logger.info("recording every datagram to %s", log_path)
        return recorder

    # -- the tap (called under the receiver's lock: buffer only) --------------------------------

    def datagram(self, data: bytes, t_received_ns: int, source: str) -> None:
        self.datagrams += 1
        try:
            self.writer.append_datagram(t_received_ns, source, data)
        except Exception:  # noqa: BLE001 - the recorder must never stop the capture
            logger.exception("packet log: cannot log a datagram")

    def tick(self, now_ns: int) -> None:
        self.ticks += 1
        try:
            self.writer.append_tick(now_ns)
        except Exception:  # noqa: BLE001
            logger.exception("packet log: cannot log a poll")

    # -- the flush thread -----------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="blobcap-recorder", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self._poll_s):
            self.writer.flush_if_due(self.clock.now_ns())

    def close(self) -> None:
        """Stop the thread, write the rest and close the log."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        self.writer.close()
        w = self.writer
        logger.info("recorded %d datagrams and %d polls (%.1f kB) to %s%s", self.datagrams, self.ticks,
                    w.bytes_written / 1e3, self.directory,
                    f"; {w.dropped} records dropped" if w.dropped else "")


@contextlib.contextmanager
def recording(directory: str | Path | None, receiver: Receiver, rig: Rig, config: PipelineConfig, *,
              clock: Clock, flush_interval_s: float = 0.5) -> Iterator[Recorder | None]:
    """Record what `receiver` gets into `directory` while the block runs (None: do nothing).
    Attach before the receiver's first call, so the log starts with its first poll."""
    if directory is None:
        yield None
        return
    ids = receiver.assembler.camera_ids
    recorder = Recorder.create(directory, rig, config, clock=clock, camera_ids=ids,
                               offsets_ns=[receiver.assembler.offset_ns(c) for c in ids],
                               flush_interval_s=flush_interval_s)
    receiver.tap = recorder
    try:
        yield recorder
    finally:
        receiver.tap = None
        recorder.close()
        _write_clock(Path(directory), receiver)


def _write_clock(directory: Path, receiver: Receiver) -> None:
    """Add each camera's final clock-sync figures to host.toml (atomically; best effort)."""
    from host.loop import clock_report

    path = directory / SETTINGS_NAME
    try:
        settings = tomllib.loads(path.read_text(encoding="utf-8"))
        settings["clock"] = clock_report(receiver.stats())
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(tomlw.dumps(settings), encoding="utf-8")
        tmp.replace(path)
    except (OSError, tomllib.TOMLDecodeError, ValueError) as exc:
        logger.warning("recording %s: could not add the clock figures to %s (%s)", directory, SETTINGS_NAME, exc)


# -- reading a recording --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Recording:
    """A recording folder, loaded: its rig, host settings, camera ids, clock offsets and log."""

    directory: Path
    rig: Rig
    config: PipelineConfig
    camera_ids: tuple[int, ...]
    offsets_ns: dict[int, int]
    log: PacketLog

    @classmethod
    def load(cls, directory: str | Path) -> "Recording":
        """Raises ConfigError naming the missing or damaged file."""
        d = Path(directory)
        if not d.is_dir():
            raise ConfigError(f"recording {d}: not a folder; give the folder written by --record DIR")
        settings_path = d / SETTINGS_NAME
        settings = tomlw.load_file(settings_path, "host settings", f"is {d} a recording?")
        if settings.get("recording_format") != RECORDING_FORMAT:
            raise ConfigError(f"host settings {settings_path}: recording_format {settings.get('recording_format')!r}, "
                              f"this host reads {RECORDING_FORMAT}")
        try:
            ids = tuple(int(c) for c in settings["camera_ids"])
            offsets = [int(o) for o in settings.get("clock_offsets_ns", [0] * len(ids))]
            host_table = settings["host"]
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"host settings {settings_path}: missing or bad key ({exc})") from exc
        if len(offsets) != len(ids):
            raise ConfigError(f"host settings {settings_path}: {len(offsets)} clock offsets for {len(ids)} cameras")
        config = host_config_from(host_table, f"host settings {settings_path}")
        rig = Rig.load(d / RIG_NAME)
        log = read_log(d / LOG_NAME)
        return cls(d, rig, config, ids, dict(zip(ids, offsets)), log)

    @property
    def duration_ns(self) -> int:
        """First to last record, host ns (0 for an empty log)."""
        recs = self.log.records
        return recs[-1].t_ns - recs[0].t_ns if recs else 0

    @property
    def datagrams(self) -> int:
        return sum(isinstance(r, Datagram) for r in self.log.records)


# -- replay ---------------------------------------------------------------------------------------


class NoLink:
    """The link of a Receiver fed by hand (a replay, offline processing): never read (the
    datagrams are handed in), answers nothing, closes quietly."""

    url = "replay"

    def close(self) -> None:
        pass


class LogReplay:
    """The `receiver` of `host.loop.run` for a replay: each `next_groups` feeds the recording's
    records to a real Receiver, each at its logged time on `clock` (a FakeClock), until some group
    is ready. When the log is exhausted it sets `stop`. rate: "max" or "realtime" (paced on
    `pace_clock` by the logged times)."""

    def __init__(self, rec: Recording, *, rate: str = "max", stop: threading.Event | None = None,
                 pace_clock: Clock | None = None) -> None:
        if rate not in RATES:
            raise ConfigError(f"replay rate {rate!r} is not one of {', '.join(RATES)}")
        records = rec.log.records
        self.t_first_ns = records[0].t_ns if records else rec.log.header.t_start_ns
        self.clock = FakeClock(self.t_first_ns)
        self.receiver = Receiver(NoLink(), rec.camera_ids, rec.config.receiver, self.clock, rec.offsets_ns)
        self.rate = rate
        self.stop = stop or threading.Event()
        self.pace_clock = pace_clock or SystemClock()
        self._records = iter(records)
        self._wall0_ns: int | None = None
        self.records_played = 0
        self.exhausted = False

    def next_groups(self, timeout_s: float = 0.0) -> list[Group]:
        for rec in self._records:
            if self.rate == "realtime":
                if self._wall0_ns is None:
                    self._wall0_ns = self.pace_clock.now_ns()
                if not self.pace_clock.sleep_until(self._wall0_ns + rec.t_ns - self.t_first_ns, self.stop):
                    # Stopped while waiting: this record is not played (a live host stopped then
                    # would not have received it either).
                    return []
            self.clock.sleep_until(rec.t_ns)   # a FakeClock: jumps there (never back)
            self.records_played += 1
            if isinstance(rec, Datagram):
                groups = self.receiver.handle(rec.data, rec.t_ns, rec.source)
            else:
                groups = self.receiver.poll(rec.t_ns)
            if groups:
                return groups
        self.exhausted = True
        self.stop.set()
        return []

    def stats(self) -> ReceiverStats:
        return self.receiver.stats()

    def all_ended(self) -> bool:
        return self.receiver.all_ended()


@dataclass(frozen=True)
class ReplayResult:
    loop: LoopStats
    receiver: ReceiverStats
    records_played: int
    records: int
    exhausted: bool
    recorded_s: float
    wall_s: float
    latencies_ns: tuple[int, ...]


def replay(rec: Recording, *, rate: str = "max", sinks: Sequence[Callable[[PoseFrame], None]] = (),
           stop: threading.Event | None = None, frames: int | None = None, poses: int | None = None,
           pace_clock: Clock | None = None) -> ReplayResult:
    """Run `rec` through the host pipeline (`host.loop.run` with a `LogReplay` for receiver and
    its FakeClock), handing every pose to `sinks`. Ends at the end of the log, after the first
    `frames` frames or `poses` poses, or when `stop` is set."""
    stop = stop or threading.Event()
    source = LogReplay(rec, rate=rate, stop=stop, pace_clock=pace_clock)
    pipeline = Pipeline(rec.rig, rec.config)
    latencies: list[int] = []
    t0 = time.perf_counter()
    stats = run(source, pipeline, clock=source.clock, frames=frames, poses=poses, stop=stop,
                sinks=[lambda pose: latencies.append(pose.latency_ns), *sinks])
    wall_s = time.perf_counter() - t0
    return ReplayResult(loop=stats, receiver=source.stats(), records_played=source.records_played,
                        records=len(rec.log.records), exhausted=source.exhausted,
                        recorded_s=rec.duration_ns / 1e9, wall_s=wall_s, latencies_ns=tuple(latencies))
