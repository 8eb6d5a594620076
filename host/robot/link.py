# SPDX-License-Identifier: MIT
"""The robot link: a thread that streams the latest pose to a servo bus at a fixed rate, safely.

    link = RobotLink(profile, opener=lambda: open_robot_bus(profile, "/dev/ttyUSB0"), clock=clock)
    link.start()
    run(receiver, pipeline, clock=clock, sinks=[link.submit])   # the fusion loop: never blocks
    ...
    link.shutdown(torque_off=False)    # stop following, hold, park slowly in the safe pose
    link.close()

Real-time rules (DESIGN.md §5): `submit` stores a reference in a one-slot hand-off (latest value
wins; O(1), no lock the link holds for longer than an assignment), so fusion never waits on the
robot. The thread wakes every 1/rate_hz s (the profile's ``rate_hz``, 50 by default); per tick,
`step` does, in order: (re)connect if needed → take the newest pose if it is new → retarget and
1€-filter it with its capture timestamp (`host.robot.retarget.Retargeter`) → the safety state machine
(`host.robot.retarget.Governor`: limits, watchdog, ramps, e-stop, parking) → encode → one `write_goals`
(one packet: a Sync Write, a Set Multiple Targets, an SSC-32 group line).

Connecting (start-up and every reconnect): ping every servo of the profile (a silent one is
reported by id in ``missing_ids`` and the log; the others are driven), read back where the
servos are when the bus measures it (Dynamixel), else start from the last command of this run or,
the first time, from the profile's safe pose (Maestro, SSC-32 report only what they were told:
robot.md §0), write that as the goal, set each servo's speed limit where the protocol has one,
torque on, and arm the governor there: it ramps slowly from that position to the operator.

Faults: an exception from the bus (the port vanished, an I/O error, a timeout) is counted and
reported (``errors``, ``last_error``), the bus is dropped and the governor disarmed, and the link
reconnects with exponential backoff (``backoff_s``: 0.5 s doubling to 5 s) while the host keeps
capturing. On a bus that measures positions a health read every ``health_interval_s`` reports a
servo that stops answering by id (``silent_ids``); it is pinged again each health read until it
answers.

E-stop: `estop()` (from any thread, or a signal handler) freezes the robot where it was last
commanded, until `release()`. The CLI wires SIGUSR1 to it and serves `ControlServer`, a Unix
socket that ``blobcap-host robot estop [--release]`` talks to (`send_control`).

Torque is switched off only by `shutdown(torque_off=True)`, and only once the governor has parked
the robot in its safe pose; `close()` never switches it off (a standing robot must not drop).

`relaying(RelayConfig(...))` is what ``blobcap-host run/demo --robot`` use: it opens the port
first (a missing one is a one-line DeviceNotFound naming it), starts the simulated robot for
``--robot sim`` (`host.robot.simulated`), serves the e-stop socket, installs SIGUSR1, attaches
`Relay.console_state` to the status board, and parks the robot at the end. `hold_pose` drives
fixed servo angles instead of poses (``blobcap-host robot pose``).

`state()` (any thread) is the link's report; the web console's ``robot`` section is the same with
``servos`` reduced to name → commanded degrees (`Relay.console_state`)::

    {"link": "connecting" | "connected" | "reconnecting" | "dry-run" | "closed",
     "safety": "disarmed" | "hold" | "ramping" | "engaged" | "safe_pose" | "estop" | "stopping" |
               "parking" | "parked",
     "profile": str, "protocol": str, "port": str, "rate_hz": float, "commands_per_s": float,
     "commands": int, "errors": int, "last_error": str | None, "reconnects": int,
     "missing_ids": [int], "silent_ids": [int], "pose_age_ms": float | None, "rejected": int,
     "overruns": int, "tick_ms_p99": float | None, "torque": "on" | "off" | "unknown",
     "dry_run": bool, "estop": bool, "bad_poses": int,     # estop: latched until released
     "servos": {name: {"id": int, "target_deg": float | None, "command_deg": float | None,
                       "units": int | None, "present_deg": float | None}}}
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import math
import os
import socket
import stat
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hal.clock import Clock, SystemClock
from hal.errors import DeviceError, DeviceTimeout, HalError
from host.robot.retarget import Command, Governor, Retargeter, RobotProfile, SafetyState

__all__ = ["ControlServer", "DryRunPort", "Relay", "RelayConfig", "RobotLink", "default_control_path", "dry_run_bus",
           "estop_on_signal", "format_relay", "open_robot_bus", "relaying", "send_control", "speed_units"]

logger = logging.getLogger(__name__)

_BLOBS = {"head": 0, "left_hand": 1, "right_hand": 2, "left_foot": 3, "right_foot": 4, "torso": 5}


# -- buses ----------------------------------------------------------------------------------------

def _options(profile: RobotProfile) -> dict[str, Any]:
    """Per-protocol bus options: the SSC-32 interpolates each group move over one command period."""
    return {"move_time_ms": round(1000 / profile.rate_hz)} if profile.protocol == "ssc32" else {}


def open_robot_bus(profile: RobotProfile, port: str, *, timeout_s: float = 0.05):
    """Open `port` (a device path or pyserial URL) at the profile's baud rate with its protocol's
    driver (`hal.servo.open_bus`). DeviceNotFound names a missing port."""
    from hal.servo import open_bus

    return open_bus(profile.protocol, port, baudrate=profile.baudrate, timeout_s=timeout_s, **_options(profile))


class DryRunPort:
    """A pyserial stand-in that opens nothing: every write is logged as hex (and kept in `sent`,
    the last `keep` packets); reads return nothing (so a ping times out: dry runs do not ping)."""

    def __init__(self, name: str = "dry-run", *, log: Callable[[str], None] | None = None, keep: int = 1000) -> None:
        self.port = name
        self.name = name
        self.timeout: float | None = 0.0
        self.is_open = True
        self.sent: collections.deque[bytes] = collections.deque(maxlen=keep)
        self._log = log or (lambda line: logger.info("%s", line))

    def write(self, data: bytes) -> int:
        data = bytes(data)
        self.sent.append(data)
        self._log(f"dry-run {self.name}: {data.hex(' ')}")
        return len(data)

    def read(self, n: int = 1) -> bytes:
        return b""

    def reset_input_buffer(self) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.is_open = False


def dry_run_bus(profile: RobotProfile, *, log: Callable[[str], None] | None = None):
    """A bus of the profile's protocol writing into a `DryRunPort` (no device is opened)."""
    from hal.servo import open_bus

    port = DryRunPort(f"dry-run:{profile.protocol}", log=log)
    bus = open_bus(profile.protocol, port, timeout_s=0.01, **_options(profile))
    bus.dry_port = port
    return bus


def speed_units(protocol: str, speed_rad_s: np.ndarray, units_per_rad: np.ndarray) -> np.ndarray | None:
    """The servos' own speed limit in the protocol's raw speed units (None: the protocol has none
    the link sets). Dynamixel 2.0 Profile Velocity 0.229 rpm/unit; 1.0 Moving Speed 0.111 rpm/unit
    (0 would mean "maximum": at least 1); Maestro 0.25 µs per 10 ms = 100 quarter-µs/s per unit;
    SSC-32 S in µs/s (the profile's units_per_rad is µs per radian there)."""
    rpm = np.asarray(speed_rad_s) * 60.0 / (2 * math.pi)
    if protocol == "dynamixel2":
        return np.clip(np.ceil(rpm / 0.229), 1, 32767).astype(np.int64)
    if protocol == "dynamixel1":
        return np.clip(np.ceil(rpm / 0.111), 1, 1023).astype(np.int64)
    if protocol == "maestro":
        return np.clip(np.ceil(np.asarray(speed_rad_s) * units_per_rad / 100.0), 1, 0x3FFF).astype(np.int64)
    if protocol == "ssc32":
        return np.clip(np.ceil(np.asarray(speed_rad_s) * units_per_rad), 1, 65535).astype(np.int64)
    return None


# -- the link -------------------------------------------------------------------------------------

class RobotLink:
    """The link thread (module docstring). `opener()` returns an open `hal.servo` bus (raising
    HalError when it cannot); it is called again for every reconnect. `port` names it in the
    report. `dry_run`: the bus is a dry-run one (no pings, no read-back, hex logged)."""

    def __init__(self, profile: RobotProfile, opener: Callable[[], Any], *, clock: Clock | None = None,
                 port: str = "", dry_run: bool = False, backoff_s: tuple[float, float] = (0.5, 5.0),
                 health_interval_s: float = 1.0, ping: bool = True) -> None:
        self.profile = profile
        self.clock = clock or SystemClock()
        self.port = port or ("dry-run" if dry_run else "?")
        self.dry_run = dry_run
        self._opener = opener
        self._backoff = (float(backoff_s[0]), float(backoff_s[1]))
        self._health_ns = round(health_interval_s * 1e9)
        self._ping = ping and not dry_run
        self.period_ns = round(1e9 / profile.rate_hz)
        self.governor = Governor(profile)
        self.retarget = Retargeter(profile)
        self._ids = list(profile.ids)
        self._blobs = self._needed_blobs()
        self._speeds = speed_units(profile.protocol, profile.max_speed_rad_s, profile.units_per_rad)
        # The hand-off slot: written by the fusion thread, read by the link thread.
        self._slot: Any = None
        self._seen_index: int | None = None
        self._requests: collections.deque[tuple[str, bool]] = collections.deque()
        self._lock = threading.Lock()   # guards the report fields below (held for assignments only)
        self._bus: Any = None
        self._link = "connecting"
        self._next_connect_ns = 0
        self._delay_s = self._backoff[0]
        self._connected_once = False
        self._commands = 0
        self._sent_ns: collections.deque[int] = collections.deque(maxlen=512)
        self._tick_ns: collections.deque[int] = collections.deque(maxlen=512)
        self._errors = 0
        self._last_error: str | None = None
        self._reconnects = 0
        self._overruns = 0
        self._missing: list[int] = []
        self._silent: list[int] = []
        self._present: dict[int, int] = {}
        self._last_units: np.ndarray | None = None
        self._last_q: np.ndarray | None = None
        self._torque = "unknown"
        self._next_health_ns = 0
        self._estop_latched = False
        self._shutdown_wanted: tuple[bool] | None = None
        self._manual: dict[int, float] | None = None
        self._bad_poses = 0
        self._state_ticks: dict[str, int] = {}
        self._lag_deg: collections.deque[np.ndarray] = collections.deque(maxlen=600)
        self._start_q: np.ndarray | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.parked = threading.Event()

    def _needed_blobs(self) -> list[int]:
        """Blobs that must be fused this frame for the pose to count as tracked (the watchdog)."""
        need = {_BLOBS["head"], _BLOBS["torso"]}
        if "arm" in self.retarget.parts:
            need |= {_BLOBS["left_hand"], _BLOBS["right_hand"]}
        if "leg" in self.retarget.parts:
            need |= {_BLOBS["left_foot"], _BLOBS["right_foot"]}
        return sorted(need)

    # -- inputs (any thread) ---------------------------------------------------------------------

    def submit(self, pose: Any) -> None:
        """A pose sink (a `host.loop.PoseFrame`): the newest one wins. Never blocks."""
        self._slot = pose

    def estop(self) -> None:
        """Freeze the robot at its last command (safe from a signal handler: it only queues)."""
        self._requests.append(("estop", False))

    def release(self) -> None:
        """Leave the e-stop: hold, then ramp slowly to the operator once tracked."""
        self._requests.append(("release", False))

    def request_shutdown(self, torque_off: bool = False) -> None:
        self._requests.append(("shutdown", bool(torque_off)))

    # -- the thread ------------------------------------------------------------------------------

    def start(self) -> "RobotLink":
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="robot-link", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        next_ns = self.clock.now_ns()
        while not self._stop.is_set():
            now = self.clock.now_ns()
            try:
                self.step(now)
            except Exception as exc:  # noqa: BLE001 - the link must outlive any one bad tick
                self._fault(now, exc, "tick")
            self._tick_ns.append(self.clock.now_ns() - now)
            next_ns += self.period_ns
            now = self.clock.now_ns()
            if now > next_ns + self.period_ns:
                # Starved (a busy machine): skip the missed ticks instead of bursting to catch up;
                # the governor's dt cap bounds the step the next tick may take.
                self._overruns += 1
                next_ns = now
            self.clock.sleep_until(next_ns, self._stop)

    def shutdown(self, torque_off: bool = False, timeout_s: float = 20.0) -> bool:
        """Stop following and park: hold, move slowly to the safe pose, then (only if asked)
        torque off. Waits up to `timeout_s` (real time) for the robot to be parked; returns whether
        it was. The thread keeps holding the safe pose until `close`."""
        self.request_shutdown(torque_off)
        if self._thread is None:
            return False
        if self.governor.state in (SafetyState.DISARMED, SafetyState.ESTOP) and not self._requests:
            return self.parked.is_set()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self._thread.is_alive():
            if self.parked.wait(0.05):
                return True
            if self.governor.state in (SafetyState.DISARMED, SafetyState.ESTOP) and not self._requests:
                break   # nothing to park: no bus, or frozen by the e-stop
        return self.parked.is_set()

    def close(self) -> None:
        """Stop the thread and release the port. Torque stays as it is (never dropped here)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._drop_bus()
        with self._lock:
            self._link = "closed"

    def __enter__(self) -> "RobotLink":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- one tick (the thread's body; tests call it directly with a FakeClock's time) --------------

    def step(self, now_ns: int) -> Command | None:
        """Connect if needed, take the newest pose, decide and send one command frame."""
        self._apply_requests(now_ns)
        if self._bus is None:
            if now_ns < self._next_connect_ns:
                return None
            if not self._connect(now_ns):
                return None
        try:
            self._take_pose(now_ns)
        except Exception:  # noqa: BLE001 - a pose that cannot be retargeted is dropped, not a bus fault
            self._bad_poses += 1
            if self._bad_poses == 1:
                logger.exception("robot link: a pose could not be retargeted (dropped; counted in bad_poses)")
        cmd = self.governor.tick(now_ns)
        self._state_ticks[cmd.state.value] = self._state_ticks.get(cmd.state.value, 0) + 1
        if cmd.q_rad is None:
            return cmd
        units = self.profile.to_units(cmd.q_rad)
        try:
            self._bus.write_goals(dict(zip(self._ids, units.tolist())))
            if cmd.torque_off:
                self._bus.set_torque(self._ids, False)
        except Exception as exc:  # noqa: BLE001 - any bus failure: report, drop, reconnect
            self._fault(now_ns, exc, "write")
            return cmd
        with self._lock:
            self._last_units, self._last_q = units, cmd.q_rad
            self._commands += 1
            self._sent_ns.append(now_ns)
        if cmd.torque_off:
            self._torque = "off"
            self.governor.disarm(now_ns)
            logger.info("robot parked in its safe pose; torque off")
            self.parked.set()
        elif cmd.state is SafetyState.PARKED and not self.parked.is_set():
            logger.info("robot parked in its safe pose; holding it (torque on)")
            self.parked.set()
        if self._health_ns and self.profile.readback and not self.dry_run and now_ns >= self._next_health_ns:
            self._next_health_ns = now_ns + self._health_ns
            self._health(now_ns)
        return cmd

    def _apply_requests(self, now_ns: int) -> None:
        while self._requests:
            what, flag = self._requests.popleft()
            if what == "estop":
                self._estop_latched = True
                if self.governor.state is not SafetyState.ESTOP:
                    logger.warning("robot e-stop: holding position")
                self.governor.estop(now_ns)
            elif what == "release":
                self._estop_latched = False
                if self.governor.state is SafetyState.ESTOP:
                    logger.warning("robot e-stop released: holding, then ramping slowly to the operator")
                self.governor.release(now_ns)
            elif what == "shutdown":
                self._shutdown_wanted = (flag,)
                self.governor.shutdown(now_ns, flag)

    def hold_pose(self, targets_rad: Mapping[str, float] | None) -> None:
        """Drive the robot to fixed servo angles instead of poses (`blobcap-host robot pose`):
        servo name → angle (radians, servo frame); servos not named stay where the link found
        them. The target is re-stamped fresh every tick, so the watchdog never fires; the governor
        still ramps, clamps and limits. None: follow poses again."""
        if targets_rad is None:
            self._manual = None
            return
        self._manual = {self.profile.index(name): float(q) for name, q in targets_rad.items()}

    def _take_pose(self, now_ns: int) -> None:
        if self._manual is not None:
            if self._start_q is not None:
                q = self._start_q.copy()
                for k, v in self._manual.items():
                    q[k] = v
                self.governor.set_target(q, now_ns)
            return
        pose = self._slot
        if pose is None or pose.index == self._seen_index:
            return
        self._seen_index = pose.index
        ik = pose.ik
        if ik is None:
            return
        valid = getattr(pose.fused, "valid", None)
        if valid is not None and not all(bool(valid[b]) for b in self._blobs):
            return   # a needed blob was held, not seen: not a fresh pose for the watchdog
        q = self.retarget(ik.pose, pose.t_capture_ns)
        self.governor.set_target(q, pose.t_capture_ns)

    # -- connecting --------------------------------------------------------------------------------

    def _connect(self, now_ns: int) -> bool:
        try:
            bus = self._opener()
        except Exception as exc:  # noqa: BLE001 - HalError mostly; anything else is reported the same way
            self._fault(now_ns, exc, "open")
            return False
        try:
            start = self._prepare(bus)
        except Exception as exc:  # noqa: BLE001
            with contextlib.suppress(Exception):
                bus.close()
            self._fault(now_ns, exc, "start-up")
            return False
        self._bus = bus
        if self._connected_once:
            self._reconnects += 1
            logger.info("robot link: reconnected to %s", self.port)
        self._connected_once = True
        self._delay_s = self._backoff[0]
        self._torque = "on"
        self.governor.arm(now_ns, start)
        self._start_q = self.profile.safe_rad.copy() if start is None else np.asarray(start, dtype=np.float64).copy()
        # What the operator asked for before the fault still holds after it.
        if self._estop_latched:
            self.governor.estop(now_ns)
        elif self._shutdown_wanted is not None:
            self.governor.shutdown(now_ns, self._shutdown_wanted[0])
        with self._lock:
            self._link = "dry-run" if self.dry_run else "connected"
        return True

    def _prepare(self, bus: Any) -> np.ndarray | None:
        """Ping, read back, write the start as the goal, speed limits, torque on. Returns the start."""
        if self._ping:
            missing = []
            for i in self._ids:
                try:
                    bus.ping(i)
                except DeviceTimeout:
                    missing.append(i)
            if len(missing) == len(self._ids):
                raise DeviceTimeout(f"no servo of {self.profile.source} answers on {self.port} "
                                    f"(ids {', '.join(map(str, missing))}); check power, baud rate "
                                    f"({self.profile.baudrate}) and the protocol ({self.profile.protocol})")
            if missing:
                logger.warning("robot link: servo %s on %s did not answer the ping; driving the others",
                               ", ".join(map(str, missing)), self.port)
            with self._lock:
                self._missing = missing
                self._silent = list(missing)
        start = None
        if getattr(bus, "feedback", "") == "measured" and not self.dry_run:
            present = [i for i in self._ids if i not in self._missing]
            got = bus.read_positions(present) or {}
            self._present = dict(got)
            known = np.array([i in got for i in self._ids])
            units = np.array([got.get(i, 0) for i in self._ids], dtype=np.float64)
            start = np.where(known, self.profile.from_units(units), np.nan)
            # A silent servo starts where it was last told, else at its safe angle.
            fallback = self._last_q if self._last_q is not None else self.profile.safe_rad
            start = np.where(np.isfinite(start), start, fallback)
        elif self._last_q is not None:
            start = self._last_q.copy()   # no read-back: where this run last commanded
        # None → the governor starts at the safe pose (module docstring).
        first = self.profile.safe_rad if start is None else start
        bus.write_goals({i: int(u) for i, u in zip(self._ids, self.profile.to_units(first))})
        if self._speeds is not None and hasattr(bus, "set_speed"):
            bus.set_speed({i: int(s) for i, s in zip(self._ids, self._speeds)})
        bus.set_torque(self._ids, True)
        return start

    def _health(self, now_ns: int) -> None:
        """Read positions; name servos that stop (or start again) answering."""
        bus = self._bus
        good = [i for i in self._ids if i not in self._silent]
        try:
            got = bus.read_positions(good) or {}
            self._present.update(got)
            if got and self._last_q is not None and self.governor.state is SafetyState.ENGAGED:
                # How far the servos trail what they were told while following (read-back buses).
                k = [n for n, i in enumerate(self._ids) if i in got]
                present = self.profile.from_units(np.array([got[self._ids[n]] for n in k]))
                self._lag_deg.append(np.degrees(np.abs(present - self._last_q[k])))
        except DeviceTimeout:
            newly = []
            for i in good:   # which one: one read each (only when something went silent)
                try:
                    self._present.update(bus.read_positions([i]) or {})
                except DeviceTimeout:
                    newly.append(i)
            if newly:
                msg = f"servo {', '.join(map(str, newly))} on {self.port} stopped answering"
                logger.warning("robot link: %s", msg)
                with self._lock:
                    self._silent = sorted(set(self._silent) | set(newly))
                    self._errors += 1
                    self._last_error = msg
        except Exception as exc:  # noqa: BLE001
            self._fault(now_ns, exc, "read")
            return
        for i in list(self._silent):
            try:
                bus.ping(i)
            except DeviceTimeout:
                continue
            except Exception as exc:  # noqa: BLE001
                self._fault(now_ns, exc, "ping")
                return
            logger.info("robot link: servo %d on %s answers again", i, self.port)
            with self._lock:
                self._silent = [s for s in self._silent if s != i]
                self._missing = [s for s in self._missing if s != i]

    def _fault(self, now_ns: int, exc: BaseException, doing: str) -> None:
        text = " ".join(str(exc).split()) or type(exc).__name__
        first = self._last_error != text
        with self._lock:
            self._errors += 1
            self._last_error = text
            self._link = "reconnecting" if self._connected_once else "connecting"
        if self._bus is not None or first:
            logger.warning("robot link (%s): %s; retrying in %.1f s, capture goes on", doing, text, self._delay_s)
        self._drop_bus()
        if not isinstance(exc, (HalError, OSError)):
            logger.debug("robot link %s failure", doing, exc_info=exc)
        self.governor.disarm(now_ns)
        self._torque = "unknown"
        self._next_connect_ns = now_ns + round(self._delay_s * 1e9)
        self._delay_s = min(self._backoff[1], self._delay_s * 2)

    def _drop_bus(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.close()

    # -- the report ------------------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """The link's report (module docstring: the schema). Any thread."""
        now = self.clock.now_ns()
        with self._lock:
            sent = list(self._sent_ns)
            units, q = self._last_units, self._last_q
            out: dict[str, Any] = {
                "link": self._link, "safety": self.governor.state.value, "profile": self.profile.name,
                "protocol": self.profile.protocol, "port": self.port, "rate_hz": self.profile.rate_hz,
                "commands": self._commands, "errors": self._errors, "last_error": self._last_error,
                "reconnects": self._reconnects, "missing_ids": list(self._missing), "silent_ids": list(self._silent),
                "rejected": self.governor.rejected, "overruns": self._overruns, "torque": self._torque,
                "dry_run": self.dry_run, "estop": self._estop_latched, "bad_poses": self._bad_poses}
        recent = [t for t in sent if now - t <= 1_000_000_000]
        out["commands_per_s"] = (len(recent) - 1) / ((recent[-1] - recent[0]) / 1e9) \
            if len(recent) >= 2 and recent[-1] > recent[0] else 0.0
        t_target = self.governor.t_target_ns
        out["pose_age_ms"] = None if t_target is None else (now - t_target) / 1e6
        ticks = list(self._tick_ns)
        out["tick_ms_p99"] = float(np.percentile(ticks, 99)) / 1e6 if ticks else None
        target = self.governor.target
        present = dict(self._present)
        servos = {}
        for k, s in enumerate(self.profile.servos):
            p = present.get(s.id)
            servos[s.name] = {
                "id": s.id,
                "target_deg": None if target is None else round(math.degrees(float(target[k])), 2),
                "command_deg": None if q is None else round(math.degrees(float(q[k])), 2),
                "units": None if units is None else int(units[k]),
                "present_deg": None if p is None else round(math.degrees(
                    (p - float(self.profile.centre_units[k])) / float(self.profile.units_per_rad[k])), 2)}
        out["servos"] = servos
        return out

    @property
    def estopped(self) -> bool:
        """Whether an e-stop is latched (it survives reconnects until `release`)."""
        return self._estop_latched

    def summary(self) -> dict[str, Any]:
        """The figures for a run's report: state() without the per-servo table, plus the share of
        the link's ticks spent in each safety state (``state_share``)."""
        s = self.state()
        s.pop("servos", None)
        ticks = dict(self._state_ticks)
        total = sum(ticks.values())
        s["state_share"] = {k: v / total for k, v in ticks.items()} if total else {}
        lag = np.concatenate(list(self._lag_deg)) if self._lag_deg else np.zeros(0)
        s["follow_lag_deg"] = None if not lag.size else {
            "median": float(np.median(lag)), "p95": float(np.percentile(lag, 95)), "max": float(lag.max()),
            "reads": len(self._lag_deg)}
        return s


# -- the e-stop's local mechanism -----------------------------------------------------------------

def default_control_path() -> Path:
    """Where a running link listens for ``blobcap-host robot estop``: $XDG_RUNTIME_DIR (per user,
    tmpfs) or the temp folder, one socket per user."""
    base = os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()
    return Path(base) / f"blobcap-robot-{os.getuid()}.sock"


def _clear_stale_socket(path: Path) -> None:
    """Make `path` free to bind, or say why it is not (DeviceError, one line).

    A link killed with SIGKILL (or a crash of the interpreter) runs no clean-up, so its socket file
    stays behind with nobody listening: connecting is refused, and that file alone would make every
    later link fail to bind. So: a socket whose connect is refused is removed; one that accepts (or
    whose backlog is full: a busy listener) belongs to a live link, which we must not displace.
    Only a connect tells the two apart, not a command: a live link that answers slowly or oddly is
    still live. Anything that is not a socket is somebody's file and is left alone."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        return
    except OSError as exc:
        raise DeviceError(f"robot control socket {path}: cannot inspect it ({exc.strerror}); "
                          f"give --control PATH") from exc
    if not stat.S_ISSOCK(mode):
        raise DeviceError(f"robot control socket {path}: exists and is not a socket; "
                          f"remove it or give --control PATH")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(str(path))
    except ConnectionRefusedError:     # nobody listens: left by a link that died without cleaning up
        path.unlink(missing_ok=True)
        logger.info("robot control socket %s: removed a stale socket (no link was listening)", path)
        return
    except FileNotFoundError:          # removed while we looked: free
        return
    except (TimeoutError, BlockingIOError):   # backlog full: a listener is there, only busy
        pass
    except OSError as exc:
        raise DeviceError(f"robot control socket {path}: cannot probe it ({exc.strerror or exc}); "
                          f"remove it or give --control PATH") from exc
    finally:
        probe.close()
    raise DeviceError(f"robot control socket {path}: another robot link is running; "
                      f"stop it or give --control PATH")


class ControlServer:
    """A Unix stream socket serving one-line commands to a link: ``estop``, ``release``,
    ``state``; each answered by one JSON line (the link's `state()`, or ``{"error": ...}``)."""

    COMMANDS = ("estop", "release", "state")

    def __init__(self, link: RobotLink, path: Path | str | None = None) -> None:
        self.link = link
        self.path = Path(path) if path is not None else default_control_path()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self) -> "ControlServer":
        _clear_stale_socket(self.path)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(str(self.path))
        except OSError as exc:
            sock.close()
            raise DeviceError(f"robot control socket {self.path}: cannot listen ({exc.strerror})") from exc
        os.chmod(self.path, 0o600)   # only this user may e-stop (or release) the robot
        sock.listen(4)
        sock.settimeout(0.2)
        self._sock = sock
        self._thread = threading.Thread(target=self._serve, name="robot-control", daemon=True)
        self._thread.start()
        return self

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with conn:
                conn.settimeout(1.0)
                try:
                    line = conn.makefile("rb").readline(256).decode("ascii", "replace").strip().lower()
                    if line == "estop":
                        self.link.estop()
                    elif line == "release":
                        self.link.release()
                    if line in self.COMMANDS:
                        reply = {"ok": True, "command": line, "state": self.link.summary()}
                    else:
                        reply = {"ok": False, "error": f"unknown command {line!r}; known: {', '.join(self.COMMANDS)}"}
                    conn.sendall((json.dumps(reply, default=str) + "\n").encode())
                except OSError:
                    continue

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()
            with contextlib.suppress(OSError):
                self.path.unlink()

    def __enter__(self) -> "ControlServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def send_control(command: str, path: Path | str | None = None, *, timeout_s: float = 2.0) -> dict[str, Any]:
    """Send one command to a running link's `ControlServer`; its JSON answer. DeviceNotFound when
    no link listens there."""
    p = Path(path) if path is not None else default_control_path()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        sock.connect(str(p))
        sock.sendall(command.encode("ascii") + b"\n")
        data = sock.makefile("rb").readline(1 << 16)
    except (FileNotFoundError, ConnectionRefusedError) as exc:
        from hal.errors import DeviceNotFound

        raise DeviceNotFound(f"robot control socket {p}: no robot link is running there (start one with "
                             f"blobcap-host run --robot ..., or give --control PATH)") from exc
    except OSError as exc:
        raise DeviceError(f"robot control socket {p}: {exc.strerror or exc}") from exc
    finally:
        sock.close()
    try:
        return json.loads(data)
    except ValueError as exc:
        raise DeviceError(f"robot control socket {p}: a reply that is not JSON ({data[:60]!r})") from exc


@contextlib.contextmanager
def estop_on_signal(link: RobotLink, signum: int | None = None) -> Iterator[None]:
    """SIGUSR1 (default) e-stops `link` while the block runs (main thread only; else a no-op)."""
    import signal as _signal

    signum = _signal.SIGUSR1 if signum is None else signum
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = _signal.getsignal(signum)
    _signal.signal(signum, lambda s, f: link.estop())
    try:
        yield
    finally:
        _signal.signal(signum, previous)



# -- a relay for `blobcap-host run` / `demo` ------------------------------------------------------

@dataclass(frozen=True)
class RelayConfig:
    """What `blobcap-host run/demo --robot` relays to. port: a device path or pyserial URL, or
    "sim" (start the profile's simulated robot on a pseudo-terminal). profile: the robot profile
    TOML. dry_run: log the command frames (hex) instead of opening a port. control: the e-stop
    socket (None: `default_control_path()`); serve_control: whether to serve it. torque_off: after
    parking at the end, switch torque off (default: the robot stays in its safe pose, holding).
    park_timeout_s: how long the end waits for the robot to park."""

    port: str
    profile: Path
    dry_run: bool = False
    control: Path | None = None
    serve_control: bool = True
    torque_off: bool = False
    park_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if not isinstance(self.port, str) or not self.port:
            raise ValueError("the robot port must be a device path, a pyserial URL or 'sim'")
        if not self.park_timeout_s > 0:
            raise ValueError(f"park_timeout_s must be > 0, not {self.park_timeout_s!r}")


class Relay:
    """A running relay: the `link`, the simulated robot (`sim`, or None) and the `profile`."""

    def __init__(self, link: RobotLink, sim: Any, control: ControlServer | None) -> None:
        self.link = link
        self.sim = sim
        self.control = control
        self.profile = link.profile

    def submit(self, pose: Any) -> None:
        self.link.submit(pose)

    def console_state(self) -> dict[str, Any]:
        """The board's ``robot`` section: the link's state, servos as name → commanded degrees."""
        s = self.link.state()
        commanded = [v["command_deg"] for v in s["servos"].values()]
        s["servos"] = {n: v["command_deg"] for n, v in s["servos"].items()}
        if self.sim is not None:
            s["sim_port"] = self.sim.port
        s["figure"] = self._figure(commanded)
        return s

    def _figure(self, commanded_deg: list[float | None]) -> dict[str, Any]:
        """The console's stick figure (`host.robot.figure`): where the simulated servos are, or
        what was last commanded to a real robot (which may not report where it is)."""
        from host.robot.figure import servo_sources, stick_figure

        if self.sim is not None:
            snap = self.sim.snapshot()
            units = [snap[s.id].present if s.id in snap and snap[s.id].present else np.nan for s in self.profile.servos]
            q, what = self.profile.from_units(np.array(units, dtype=np.float64)), "simulated servos' positions"
        else:
            q = np.radians([np.nan if d is None else d for d in commanded_deg])
            what = "commanded positions"
        fig = stick_figure(servo_sources(self.profile, q))
        fig["from"] = what
        return fig

    def summary(self) -> dict[str, Any]:
        """The run report's ``robot`` figures: the link's, its state history, and the simulated
        robot's view (packets decoded, bad checksums, how far each servo lags its goal)."""
        out = self.link.summary()
        history: list[str] = []
        for _, st in self.link.governor.transitions:
            if not history or history[-1] != st.value:
                history.append(st.value)
        out["states"] = history
        if self.sim is not None:
            from host.robot.simulated import sim_lag_deg

            stats = self.sim.sim.stats
            lag = sim_lag_deg(self.profile, self.sim.snapshot())
            out["sim"] = {"port": self.sim.port, "packets": stats.packets, "bytes": stats.bytes_in,
                          "bad_checksum": stats.bad_checksum, "protocol_errors": stats.protocol_errors,
                          "lag_deg_median": float(np.nanmedian(lag)) if np.isfinite(lag).any() else None,
                          "lag_deg_max": float(np.nanmax(lag)) if np.isfinite(lag).any() else None}
        return out


@contextlib.contextmanager
def relaying(config: RelayConfig | None, *, clock: Clock | None = None, board: Any = None,
             say: Callable[[str], None] | None = None) -> Iterator[Relay | None]:
    """Run a robot relay for the block (None: no robot; yields None). Opens the port first, so a
    missing one is a one-line DeviceNotFound naming it before anything else starts; serves the
    e-stop socket; attaches the link's state to `board` (the console's ``robot`` section). On exit:
    park slowly in the safe pose (torque off after, only with ``torque_off``), then close. A
    second Ctrl-C while parking leaves the robot holding where it is (torque on)."""
    if config is None:
        yield None
        return
    from host.robot.retarget import load_profile

    tell = say or (lambda text: logger.info("%s", text))
    profile = load_profile(config.profile)
    sim = None
    with contextlib.ExitStack() as stack:
        if config.port == "sim" and not config.dry_run:
            from host.robot.simulated import start_sim

            sim = start_sim(profile)
            stack.callback(sim.close)
        port = "dry-run" if config.dry_run else (sim.port if sim is not None else config.port)
        if config.dry_run:
            opener: Callable[[], Any] = lambda: dry_run_bus(profile)  # noqa: E731
        else:
            first = [open_robot_bus(profile, port)]   # fail now, with the port's name, if it is not there

            def opener() -> Any:
                return first.pop() if first else open_robot_bus(profile, port)

        link = RobotLink(profile, opener, clock=clock, port=port, dry_run=config.dry_run)
        control = None
        if config.serve_control:
            control = ControlServer(link, config.control)
            control.start()
            stack.callback(control.close)
        relay = Relay(link, sim, control)
        link.start()
        stack.callback(link.close)
        if board is not None:
            board.attach(robot=relay.console_state)
        tell(f"robot: {profile.name} on {port}{' (simulated)' if sim is not None else ''}, "
             f"{profile.rate_hz:g} commands/s; e-stop: kill -USR1 {os.getpid()} or blobcap-host robot estop"
             + (f" --control {control.path}" if control is not None and config.control is not None else ""))
        try:
            with estop_on_signal(link):
                yield relay
        finally:
            if link.governor.state is SafetyState.ESTOP or link.estopped:
                tell("robot: e-stopped; left holding where it is")
            else:
                tell("robot: parking slowly in the safe pose"
                     + (" (Ctrl-C again leaves it holding where it is)" if sim is None else ""))
                try:
                    parked = link.shutdown(torque_off=config.torque_off, timeout_s=config.park_timeout_s)
                except KeyboardInterrupt:
                    link.estop()
                    time.sleep(3 * link.period_ns / 1e9)
                    tell("robot: parking interrupted; holding where it is (torque on)")
                    raise
                if not parked:
                    tell("robot: not parked (no bus, or it timed out); holding where it was last commanded")


def format_relay(summary: Mapping[str, Any]) -> str:
    """The demo/run summary's robot line(s)."""
    s = summary
    states = list(s.get("states", []))
    path = " → ".join(states) if len(states) <= 8 else " → ".join(states[:3] + ["…"] + states[-3:])
    share = ", ".join(f"{k} {100 * v:.0f}%" for k, v in sorted((s.get("state_share") or {}).items(),
                                                              key=lambda kv: -kv[1]))
    line = (f"robot: {s['profile']} on {s['port']}: {s['commands']} command frames at {s['commands_per_s']:.1f}/s, "
            f"{s['errors']} errors, {s['reconnects']} reconnects\n  safety states {path}"
            + (f" ({len(states)} changes; time: {share})" if share else ""))
    if s.get("missing_ids"):
        line += f"; servos {', '.join(map(str, s['missing_ids']))} missing"
    if s.get("last_error"):
        line += f"\n  last error: {s['last_error']}"
    lag = s.get("follow_lag_deg")
    if lag:
        line += (f"\n  servos trail their commands while engaged (read back, {lag['reads']} reads): "
                 f"{lag['median']:.1f}° median, {lag['p95']:.1f}° p95")
    sim = s.get("sim")
    if sim:
        med, worst = sim.get("lag_deg_median"), sim.get("lag_deg_max")
        med_s = "-" if med is None else f"{med:.1f}"
        worst_s = "-" if worst is None else f"{worst:.1f}"
        line += (f"\n  simulated robot: {sim['packets']} packets decoded, {sim['bad_checksum']} bad checksums, "
                 f"{sim['protocol_errors']} protocol errors; at the end servos are {med_s}° median, {worst_s}° max "
                 f"from their goals")
    return line
