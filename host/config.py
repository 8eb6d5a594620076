# SPDX-License-Identifier: MIT
"""The host's configuration: one frozen tree, from a TOML file, the command line overriding it.

    blobcap-host run --config /etc/blobcap/host.toml [--fps 60 ...]   # options override the file
    blobcap-host run --config host.toml --print-config                # the effective tree, as TOML

The file is `HostConfig`'s fields, a table per nested dataclass (`hal.config` reads it and
names any wrong key with the file); every key is optional except where a command needs it
(`run` needs ``rig``). Relative paths are relative to the file. `deploy/host/` has examples;
``--print-config`` writes every key with its value, a complete file to start from:

    rig = "rig.toml"                  # the rig calibration (anipose / Pose2Sim TOML)
    listen = "udp://0.0.0.0:5005"     # where the edges send
    key = "/etc/blobcap/rig.key"      # the rig key (blobcap-host key new)
    [pipeline]                        # host.loop.PipelineConfig: fusion, IK, receiver, ...
    height_m = 1.75
    [pipeline.fusion]
    method = "lsq"
    [pipeline.receiver]
    fps = 30.0
    [console]                         # the operator's console (ConsoleOptions)
    address = "127.0.0.1:8080"
    [render]                          # the live view's worker (host.space.worker.WorkerConfig)
    [output]                          # recordings, exports, the report (OutputPaths)
    [stream]                          # live streams out (StreamOptions)
    vmc = ["127.0.0.1:39539"]         # VMC protocol receivers (VSeeFace, Warudo, EVMC4U)
    osc = []                          # plain OSC of blobs and joints (TouchDesigner, Max)
    lsl = "blobcap"                   # a Lab Streaming Layer outlet (LabRecorder)
    rerun = "rerun+http://127.0.0.1:9876/proxy"   # a Rerun viewer (output.rrd: a Rerun file)
    [robot]                           # the robot relay (RobotOptions)
    port = "/dev/ttyUSB0"
    profile = "op3-xm430"
    [demo]                            # blobcap-host demo only (DemoOptions)
    motion = "exercise"

`override` applies the command line (dotted keys: ``{"pipeline.receiver.fps": 60.0}``) through
the same dataclasses, so an option is checked exactly as the file's key is.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hal import tomlw
from hal.config import from_table, to_table
from hal.errors import ConfigError
from host.fusion import FusionConfig
from host.loop import PipelineConfig
from host.robot.retarget import DEFAULT_PROFILE
from host.space.worker import WorkerConfig

__all__ = ["HostConfig", "ConsoleOptions", "OutputPaths", "StreamOptions", "RobotOptions", "DemoOptions", "FusionMethod", "ReplayRate",
           "load", "override", "dumps"]


class FusionMethod(str, enum.Enum):
    """The estimator that drives the body (`host.fusion`): the paper's eq. 5-7, or least squares."""
    PAPER = "paper"
    LSQ = "lsq"


class ReplayRate(str, enum.Enum):
    """How fast `blobcap-host replay` plays a recording (`host.recording.record.replay`)."""
    REALTIME = "realtime"
    MAX = "max"


@dataclass(frozen=True)
class ConsoleOptions:
    """The operator's console. address: where the page is served, HOST:PORT (or
    http://HOST:PORT). serve: serve it at all. token: its access token (None: none on loopback,
    a fresh one printed at start elsewhere; $BLOBCAP_CONSOLE_TOKEN when set). table: the status
    table on a terminal. render: draw the live view (only while the page is served)."""

    address: str | None = None
    serve: bool = True
    token: str | None = None
    table: bool = True
    render: bool = True


@dataclass(frozen=True)
class OutputPaths:
    """What a run writes. record: a folder for every datagram (`blobcap-host replay`). bvh, csv,
    video: the poses as BVH, CSV, MP4. trc, c3d: the blobs and joints as markers for OpenSim /
    Pose2Sim (`host.recording.trc`, `host.recording.c3d`). rrd: a Rerun recording of the rig, the
    2-D and 3-D blobs and the skeleton (`host.stream.rerunlog`). report: the run's figures as JSON."""

    record: Path | None = None
    bvh: Path | None = None
    csv: Path | None = None
    video: Path | None = None
    trc: Path | None = None
    c3d: Path | None = None
    rrd: Path | None = None
    report: Path | None = None


@dataclass(frozen=True)
class StreamOptions:
    """The live streams out (`host.stream.vmc`, `host.stream.lsl`). vmc, osc: lists of "HOST:PORT"
    destinations. vmc: the
    VMC protocol over OSC (bones, root, the blobs as trackers) for VSeeFace, Warudo, Virtual
    Motion Capture, Unity's EVMC4U (they listen on 39539 by default). osc: plain OSC messages of
    the blobs and joints (``/blobcap/blob/head x y z``, ...) for TouchDesigner, Max. lsl: the
    name of a Lab Streaming Layer outlet of blobs and joints on the capture clock
    (`host.stream.lsl`; LabRecorder records it), None for none. rerun: a Rerun viewer's URL to log
    the rig, the blobs and the skeleton to live (`host.stream.rerunlog`; a file: output.rrd)."""

    vmc: tuple[str, ...] = ()
    osc: tuple[str, ...] = ()
    lsl: str | None = None
    rerun: str | None = None

    def __post_init__(self) -> None:
        if self.rerun is not None and not self.rerun.strip():
            raise ValueError("rerun: give a viewer's URL (e.g. rerun+http://127.0.0.1:9876/proxy), or leave the key out")
        if self.rerun is not None:
            from host.stream.rerunlog import is_file_target

            if is_file_target(self.rerun):     # [output] places files (its folder checked, relative to the config)
                raise ValueError(f"rerun: {self.rerun} is a file: set it as rrd in [output] (stream.rerun is a "
                                 "viewer's URL)")
        if self.lsl is not None and not self.lsl.strip():
            raise ValueError("lsl: give the stream's name (e.g. \"blobcap\"), or leave the key out for no LSL stream")
        from host.stream.vmc import parse_destination

        for key, destinations in (("vmc", self.vmc), ("osc", self.osc)):
            for d in destinations:
                try:
                    parse_destination(d)
                except ValueError as exc:
                    raise ValueError(f"{key}: {exc}") from None


@dataclass(frozen=True)
class RobotOptions:
    """The robot relay (`host.robot.link`). port: the servo bus, a device path or pyserial URL,
    or "sim" (a simulated robot on a pseudo-terminal); None: no robot. profile: a profile TOML or
    a built-in one's name. dry_run: log the frames instead of opening the port. torque_off:
    switch the torque off after parking at the end. control: the e-stop socket (None: the
    default path). park_timeout_s: how long the end waits for the robot to park."""

    port: str | None = None
    profile: str = DEFAULT_PROFILE
    dry_run: bool = False
    torque_off: bool = False
    control: Path | None = None
    park_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if self.port == "":
            raise ValueError("port: give a device path, a pyserial URL or 'sim' (or leave it out for no robot)")
        if not self.park_timeout_s > 0:
            raise ValueError(f"park_timeout_s must be > 0, not {self.park_timeout_s!r}")

    def relay(self):
        """The `host.robot.link.RelayConfig` to start, or None without a port."""
        from host.robot.link import RelayConfig

        if self.port is None:
            return None
        return RelayConfig(port=self.port, profile=Path(self.profile), dry_run=self.dry_run, control=self.control,
                           torque_off=self.torque_off, park_timeout_s=self.park_timeout_s)


@dataclass(frozen=True)
class DemoOptions:
    """`blobcap-host demo` only. cameras: the simulated arc's size (when the config has no rig).
    motion: exercise, kick, walk, idle or a .bvh clip. seconds: the live run's length. workdir:
    where set-up files and logs are kept (None: a temporary folder). compare_cameras: also fuse
    with only these cameras. isolate: each edge on its own simulated PC (root). phases: "0",
    "random" or a fraction of the frame period. impair: a bad network's spec (`hal.impair`)."""

    cameras: int = 4
    motion: str = "exercise"
    seconds: float = 20.0
    workdir: Path | None = None
    compare_cameras: tuple[int, ...] = ()
    isolate: bool = False
    phases: str = "0"
    impair: str | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.cameras <= 16:
            raise ValueError(f"cameras must be 1 to 16, not {self.cameras}")
        if not self.seconds >= 0.5:
            raise ValueError(f"seconds must be at least 0.5, not {self.seconds}")
        check_motion(self.motion)
        check_phases(self.phases)
        if self.impair is not None:
            from hal.impair import parse_spec

            try:
                parse_spec(self.impair)
            except (ValueError, ConfigError) as exc:
                raise ValueError(f"impair: {exc}") from None
        if self.impair is not None and self.isolate:
            raise ValueError("impair and isolate do not go together: the relay listens on this machine's loopback")


def check_motion(motion: str) -> None:
    """ValueError unless `motion` is a built-in motion or an existing .bvh file."""
    from hal.sim.motions import PROCEDURAL

    if motion in PROCEDURAL:
        return
    if motion.lower().endswith(".bvh"):
        if not Path(motion).is_file():
            raise ValueError(f"motion {motion!r}: no such .bvh file")
        return
    raise ValueError(f"motion {motion!r} is not one of {', '.join(PROCEDURAL)} or a .bvh file")


def check_phases(phases: str) -> None:
    if phases in ("0", "random"):
        return
    try:
        value = float(phases)
    except ValueError:
        value = -1.0
    if not 0.0 <= value < 1.0:
        raise ValueError(f"phases {phases!r}: give 0 (triggered together), random, or a fraction of the frame "
                         f"period in [0, 1)")


def _live_pipeline() -> PipelineConfig:
    # Live, only the estimator that drives the body runs: the side-by-side ones cost latency.
    return PipelineConfig(fusion=FusionConfig(method="lsq"), compare=False)


@dataclass(frozen=True)
class HostConfig:
    """Everything the host runs with (module docstring). rig: the rig calibration TOML (needed by
    `run`; `demo` builds an arc without it). listen: where the edges send (udp://HOST:PORT). key:
    the rig key file (None: unauthenticated, loopback only unless insecure). insecure: listen
    beyond loopback without a key. frames: stop after N frame periods (None: run on).
    until_end: stop once every camera's stream has ended."""

    rig: Path | None = None
    listen: str = "udp://0.0.0.0:5005"
    key: Path | None = None
    insecure: bool = False
    frames: int | None = None
    until_end: bool = False
    pipeline: PipelineConfig = field(default_factory=_live_pipeline)
    console: ConsoleOptions = field(default_factory=ConsoleOptions)
    render: WorkerConfig = field(default_factory=WorkerConfig)
    output: OutputPaths = field(default_factory=OutputPaths)
    stream: StreamOptions = field(default_factory=StreamOptions)
    robot: RobotOptions = field(default_factory=RobotOptions)
    demo: DemoOptions = field(default_factory=DemoOptions)

    def __post_init__(self) -> None:
        if not self.listen.startswith("udp://"):
            raise ValueError(f"listen {self.listen!r}: give udp://HOST:PORT, e.g. udp://0.0.0.0:5005")
        if self.frames is not None and self.frames < 1:
            raise ValueError(f"frames must be at least 1, not {self.frames}")


def load(path: str | Path) -> HostConfig:
    """The `HostConfig` in the TOML file `path`; ConfigError (one line, the file and the key)."""
    p = Path(path)
    table = tomlw.load_file(p, "host config", "deploy/host/ has examples")
    return from_table(HostConfig, table, f"host config {p}", base=p.resolve().parent)


def override(config: HostConfig, options: dict[str, Any], source: str = "command line") -> HostConfig:
    """`config` with the dotted keys of `options` set (None values are skipped: options not given).
    Each value goes through the same dataclass checks as the file's; a bad one is a ConfigError
    naming the key."""
    for dotted, value in options.items():
        if value is None:
            continue
        if isinstance(value, enum.Enum):
            value = value.value
        config = _set(config, dotted.split("."), value, source, dotted)
    return config


def _set(obj: Any, keys: list[str], value: Any, source: str, dotted: str) -> Any:
    name = keys[0]
    names = {f.name for f in dataclasses.fields(obj) if f.init}
    if name not in names:
        raise KeyError(f"{type(obj).__name__} has no field {name!r} ({dotted})")   # a bug here, not user input
    new = value if len(keys) == 1 else _set(getattr(obj, name), keys[1:], value, source, dotted)
    try:
        return dataclasses.replace(obj, **{name: new})
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{source}: {dotted}: {exc}") from None


def dumps(config: HostConfig) -> str:
    """The effective configuration as TOML text that `load` reads back to the same tree."""
    return tomlw.dumps(to_table(config))
