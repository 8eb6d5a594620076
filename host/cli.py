# SPDX-License-Identifier: MIT
"""blobcap-host: the fusion host's command.

    blobcap-host demo [--cameras 4] [--motion exercise] [--seconds 20] [--report FILE]
    blobcap-host demo ... [--isolate] [--phases 0|random|F]
    blobcap-host run --rig RIG.toml --listen udp://0.0.0.0:5005 [--frames N] [--until-end] [--report FILE]
    blobcap-host process TAKE_DIR... --edge-config FILE... [--rig RIG] [--csv ...] [--bvh ...] [--record DIR]
    blobcap-host run|demo ... [--record DIR] [--bvh OUT.bvh] [--csv OUT.csv] [--trc OUT.trc] [--c3d OUT.c3d]
                              [--video OUT.mp4]
    blobcap-host run|demo ... [--vmc HOST:PORT[,HOST:PORT...]] [--osc HOST:PORT[,...]]   (host.stream.vmc)
    blobcap-host run|demo ... [--lsl NAME]                                           (host.stream.lsl)
    blobcap-host run|demo ... [--rerun URL|FILE.rrd]; export REC --rrd FILE.rrd      (host.stream.rerunlog)
    blobcap-host replay DIR [--rate realtime|max] [--report FILE] [--bvh ...] [--csv ...] [--trc ...] [--c3d ...]
    blobcap-host export DIR [--bvh OUT.bvh] [--csv OUT.csv] [--trc OUT.trc] [--c3d OUT.c3d] [--video OUT.mp4]
    blobcap-host run|demo ... [--robot URL|sim --robot-profile FILE|NAME [--dry-run]]
    blobcap-host robot ping|pose|sim|estop|bench ...   (host.robot.cli)
    blobcap-host bench [--json] [--render | --process | --isolate | --phases | --sinks | --watch] | swivel [--json] | devices list

    blobcap-host run|demo|process --config HOST.toml [options] [--print-config]

Each command is an adapter over one library call: `run` over `host.compose.run_host`, `demo`
over `host.demo.run.run_demo` (whose host `host.compose.assemble` builds), `replay` and `export`
over `host.compose.replay`, `process` over `host.recording.process.process` (the same
`assemble`), `bench` and `swivel` over `host.bench`. Options become `host.config.HostConfig`
keys (`_configured`: the file, then the options given); known errors become one line and exit
code 1 in `hal.cli.run_app`, bad options Typer's usage error and exit code 2.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from pathlib import Path
from typing import Annotated

import typer

from hal.cli import devices, make_app, run_app, stop_on_signals
from host.config import FusionMethod, ReplayRate
from host.robot.cli import DryRunOpt, RobotOpt, RobotProfileOpt, RobotTorqueOffOpt, robot_app

app = make_app("blobcap host: fuse the cameras' blobs into one body, render it, relay it.")
app.add_typer(devices, name="devices")
app.add_typer(robot_app, name="robot")
key_app = typer.Typer(help="The rig key: what the host and the edges sign their datagrams with.",
                      no_args_is_help=True, add_completion=False, rich_markup_mode=None)
app.add_typer(key_app, name="key")
calibrate_app = typer.Typer(help="Calibrate the rig: every camera's pose from takes of a board, recorded together.",
                            no_args_is_help=True, add_completion=False, rich_markup_mode=None)
app.add_typer(calibrate_app, name="calibrate")

logger = logging.getLogger("blobcap-host")

ConfigOpt = Annotated[Path | None, typer.Option(
    "--config", metavar="FILE", help="A host config TOML (deploy/host/ has examples): every option below is a key "
                                     "there; options given here override it.")]
PrintConfigOpt = Annotated[bool, typer.Option(
    "--print-config", help="Print the effective configuration (defaults, --config, these options) as TOML and "
                           "exit without starting anything.")]
FusionOpt = Annotated[FusionMethod | None, typer.Option(
    "--fusion", help="Estimator driving the body: the paper's eq. 5-7, or weighted least squares with outlier "
                     "rejection (both are measured side by side) [default: lsq].")]
ReportOpt = Annotated[Path | None, typer.Option("--report", metavar="FILE", help="Write the run's figures as JSON.")]
ConsoleOpt = Annotated[str | None, typer.Option(
    "--console", metavar="HOST:PORT", help="Serve the live console (view, cameras, latency, blobs) here, HOST:PORT or "
                                           "http://HOST:PORT [default: 127.0.0.1:8080]. Beyond loopback it asks for a "
                                           "token (printed at start in the URL to open; --console-token sets it).")]
ConsoleTokenOpt = Annotated[str | None, typer.Option(
    "--console-token", envvar="BLOBCAP_CONSOLE_TOKEN", metavar="TOKEN",
    help="The console's access token (8+ of A-Z a-z 0-9 - _ . ~) [default: none on loopback, a fresh one printed at "
         "start elsewhere].")]
NoConsoleOpt = Annotated[bool | None, typer.Option("--no-console", help="Serve no console page.")]
TableOpt = Annotated[bool | None, typer.Option("--table/--no-table", help="On a terminal, a status table refreshed "
                                                                          "in place instead of the periodic log line "
                                                                          "[default: table].")]
RecordOpt = Annotated[Path | None, typer.Option(
    "--record", metavar="DIR", help="Record every received datagram (with the rig and these settings) into DIR, "
                                    "for `blobcap-host replay DIR`.")]
BvhOpt = Annotated[Path | None, typer.Option("--bvh", metavar="OUT.bvh", help="Write the body's motion as BVH "
                                                                              "(Y-up, metres).")]
CsvOpt = Annotated[Path | None, typer.Option("--csv", metavar="OUT.csv", help="Write the 3-D blobs and joints per "
                                                                              "pose as CSV.")]
TrcOpt = Annotated[Path | None, typer.Option(
    "--trc", metavar="OUT.trc", help="Write the 3-D blobs and joints as markers for OpenSim / Pose2Sim (TRC: Y-up, "
                                     "metres; gaps where a blob was not fused).")]
C3dOpt = Annotated[Path | None, typer.Option(
    "--c3d", metavar="OUT.c3d", help="Write the 3-D blobs and joints as C3D markers (Y-up, millimetres; invalid "
                                     "points where a blob was not fused).")]
VmcOpt = Annotated[str | None, typer.Option(
    "--vmc", metavar="HOST:PORT[,HOST:PORT...]", help="Stream the body live as VMC protocol OSC (bones, root, the "
                                                      "blobs as trackers) to these receivers: VSeeFace, Warudo, "
                                                      "Virtual Motion Capture, Unity's EVMC4U (their VMC receiver's "
                                                      "port, usually 39539).")]
OscOpt = Annotated[str | None, typer.Option(
    "--osc", metavar="HOST:PORT[,HOST:PORT...]", help="Stream the blobs and joints live as plain OSC messages "
                                                      "(/blobcap/blob/head x y z, /blobcap/joint/NAME x y z; z up, "
                                                      "metres) to these, e.g. TouchDesigner's OSC In.")]
RerunOpt = Annotated[str | None, typer.Option(
    "--rerun", metavar="URL|FILE.rrd", help="Log the rig's cameras, each camera's 2-D blobs, the 3-D blobs and the "
                                            "skeleton on the capture timeline to Rerun: a running viewer (`rerun`; "
                                            "rerun+http://127.0.0.1:9876/proxy) or an .rrd file; needs rerun-sdk "
                                            "(pip install 'blobcap[rerun]').")]
LslOpt = Annotated[str | None, typer.Option(
    "--lsl", metavar="NAME", help="Publish the blobs and joints as a Lab Streaming Layer stream of this name "
                                  "(type MoCap, 75 channels, metres, NaN gaps, timestamps at the capture instants) "
                                  "for LabRecorder and other LSL tools; needs pylsl (pip install 'blobcap[lsl]').")]
VideoOpt = Annotated[Path | None, typer.Option("--video", metavar="OUT.mp4", help="Write the rendered view as MP4.")]
RecordingArg = Annotated[Path, typer.Argument(metavar="DIR", help="A recording: the folder written by --record.")]
FramesOpt = Annotated[int | None, typer.Option(
    "--frames", "-n", min=1, metavar="N", help="Stop after the first N frames: the poses of N frame periods of "
                                                "capture time from the first.")]
KeyOpt = Annotated[Path | None, typer.Option(
    "--key", metavar="FILE", help="The rig key (make one: blobcap-host key new FILE; give every edge a copy): only "
                                  "datagrams signed with it are let in, and the answers are signed.")]
InsecureOpt = Annotated[bool | None, typer.Option(
    "--insecure", help="Listen beyond loopback without a rig key: anyone on the network can then move the avatar "
                       "and the robot.")]
AdaptiveDeadlineOpt = Annotated[bool | None, typer.Option(
    "--adaptive-deadline", help="Wait for a missing view only as long as that camera's recent arrivals varied, not half "
                                "a frame period: less latency on a lossy network, but views a busy PC delays beyond "
                                "that are lost (see the README's 'The rig key, floods and faults').")]
RenderOpt = Annotated[bool | None, typer.Option("--render/--no-render", help="Draw the live view (the avatar kicking "
                                                                             "the ball) in a render process, for the "
                                                                             "console [default: render].")]
HeightOpt = Annotated[float | None, typer.Option("--height", metavar="M", min=0.5, max=2.5,
                                                 help="The subject's height, metres [default: 1.75].")]
FpsOpt = Annotated[float | None, typer.Option("--fps", min=0.001, metavar="HZ", help="The cameras' frame rate (the grouping period) "
                                                                       "[default: 30].")]


def _configured(config: Path | None, options: dict[str, object], *, print_config: bool = False):
    """The HostConfig of --config (or the defaults) with the given `options` (dotted keys; None:
    not given) applied; with `print_config` it is printed and the command ends here."""
    from hal.errors import ConfigError
    from host import config as host_config

    cfg = host_config.load(config) if config is not None else host_config.HostConfig()
    for dotted, value in options.items():
        if isinstance(value, Path):
            value = value.absolute()    # the printed configuration means the same from any folder
        try:
            cfg = host_config.override(cfg, {dotted: value})
        except ConfigError as exc:
            flag = FLAGS.get(dotted, "--" + dotted.rsplit(".", 1)[-1].replace("_", "-"))
            raise typer.BadParameter(str(exc).split(": ", 2)[-1], param_hint=f"'{flag}'") from None
    if print_config:
        typer.echo(host_config.dumps(cfg), nl=False)
        raise typer.Exit(0)
    return cfg


# The option that sets each config key, where its name is not the key's last part.
FLAGS = {"pipeline.fusion.method": "--fusion", "pipeline.height_m": "--height", "console.address": "--console",
         "console.token": "--console-token", "console.serve": "--no-console", "robot.port": "--robot",
         "robot.profile": "--robot-profile", "robot.torque_off": "--robot-torque-off", "output.report": "--report",
         "pipeline.stats_interval_s": "--stats-interval"}


def _destinations(text: str | None) -> tuple[str, ...] | None:
    """--vmc / --osc: "HOST:PORT[,HOST:PORT...]" → the config's list (None: not given)."""
    if text is None:
        return None
    return tuple(d.strip() for d in text.split(",") if d.strip())


def _rerun_keys(target: str | None) -> dict[str, object]:
    """--rerun: an .rrd file is an output, anything else a viewer to stream to."""
    if target is None:
        return {}
    from host.stream.rerunlog import is_file_target

    return {"output.rrd": Path(target)} if is_file_target(target) else {"stream.rerun": target}


def _shared(fusion, height, fps, console, console_token, no_console, table, record, bvh, csv, video, render, robot,
            robot_profile, dry_run, adaptive_deadline, report, *, trc=None, c3d=None, vmc=None,
            osc=None, lsl=None, rerun=None) -> dict[str, object]:
    """The dotted config keys of the options `run` and `demo` share."""
    return {"pipeline.fusion.method": fusion, "pipeline.height_m": height, "pipeline.receiver.fps": fps,
            "pipeline.receiver.adaptive_deadline": adaptive_deadline, "console.address": console,
            "console.token": console_token, "console.serve": None if no_console is None else not no_console,
            "console.table": table, "console.render": render, "output.record": record, "output.bvh": bvh,
            "output.csv": csv, "output.trc": trc, "output.c3d": c3d, "output.video": video, "output.report": report,
            "stream.vmc": _destinations(vmc), "stream.osc": _destinations(osc), "stream.lsl": lsl,
            **_rerun_keys(rerun),
            "robot.port": robot,
            "robot.profile": None if robot_profile is None else str(robot_profile), "robot.dry_run": dry_run}


def _check_robot(cfg) -> None:
    if cfg.robot.port is None and cfg.robot.dry_run:
        raise typer.BadParameter("--dry-run needs --robot URL (or --robot sim)", param_hint="'--dry-run'")


@app.command()
def demo(
    config: ConfigOpt = None,
    cameras: Annotated[int | None, typer.Option("--cameras", min=1, max=16, help="Cameras in the simulated arc "
                                                                                  "[default: 4].")] = None,
    motion: Annotated[str | None, typer.Option("--motion", help="exercise, kick, walk, idle, turn or a .bvh clip "
                                                                "[default: exercise].")] = None,
    seconds: Annotated[float | None, typer.Option("--seconds", min=0.5, help="Length of the live run [default: "
                                                                               "20].")] = None,
    report: ReportOpt = None,
    fusion: FusionOpt = None,
    compare_cameras: Annotated[str | None, typer.Option(
        "--compare-cameras", metavar="I,J", help="Also fuse with only these cameras (the paper's 5.2: 1,2) and "
                                                 "report both.")] = None,
    rig: Annotated[Path | None, typer.Option("--rig", metavar="FILE", help="A rig TOML instead of the arc.")] = None,
    workdir: Annotated[Path | None, typer.Option(
        "--workdir", metavar="DIR", help="Keep set-up files and edge logs here [default: a temporary folder].")] = None,
    console: ConsoleOpt = None,
    console_token: ConsoleTokenOpt = None,
    no_console: NoConsoleOpt = None,
    table: TableOpt = None,
    record: RecordOpt = None,
    bvh: BvhOpt = None,
    csv: CsvOpt = None,
    trc: TrcOpt = None,
    c3d: C3dOpt = None,
    video: VideoOpt = None,
    vmc: VmcOpt = None,
    osc: OscOpt = None,
    lsl: LslOpt = None,
    rerun: RerunOpt = None,
    render: RenderOpt = None,
    robot: RobotOpt = None,
    robot_profile: RobotProfileOpt = None,
    dry_run: DryRunOpt = None,
    adaptive_deadline: AdaptiveDeadlineOpt = None,
    impair: Annotated[str | None, typer.Option(
        "--impair", metavar="SPEC", help="Rehearse a bad network: the edges send through an impairment relay, e.g. "
                                         "loss=0.1,duplicate=0.05,reorder=0.05,delay_ms=2,jitter_ms=1,corrupt=0.01 "
                                         "(hal.impair).")] = None,
    isolate: Annotated[bool | None, typer.Option(
        "--isolate", help="Rehearse a rig of several PCs: each edge in its own network namespace (a veth pair to "
                          "this host) and time namespace (a CLOCK_MONOTONIC hours away), synced in band. Needs "
                          "root.")] = None,
    phases: Annotated[str | None, typer.Option(
        "--phases", metavar="0|random|F", help="The simulated cameras' capture phase: 0 triggered together, "
                                               "random free-running (a phase per camera), or a fraction of the "
                                               "frame period [default: 0].")] = None,
    print_config: PrintConfigOpt = False,
) -> None:
    """Run the whole system simulated: edge processes per camera, UDP, fusion, IK, scored.

    Builds a simulated rig, runs the edges' set-up steps (background from the empty room, colours
    learned from the simulator's masks) through blobcap-edge, starts one blobcap-edge run per
    camera sending real UDP on loopback, runs the host loop in real time and prints the 3-D error
    against the simulator's ground truth, the latency and the packet counts. Ctrl-C stops
    everything cleanly. The live console is served meanwhile (--console, --no-console).
    --robot sim drives a simulated robot (the profile's, on a pseudo-terminal) from the captured
    motion and adds the robot link's figures to the summary. --isolate puts each edge on its own
    simulated PC (network and time namespaces) and reports the clock offsets the host estimated
    against the true ones. --config FILE takes the settings from a host config (its [demo] table
    for these options).
    """
    from host.demo.run import demo_config, format_report, nothing_solved, run_demo, write_report
    from host.space.console import StatusBoard, console_session

    options = _shared(fusion, height=None, fps=None, console=console, console_token=console_token,
                      no_console=no_console, table=table, record=record, bvh=bvh, csv=csv, video=video,
                      render=render, robot=robot, robot_profile=robot_profile, dry_run=dry_run,
                      adaptive_deadline=adaptive_deadline, report=report, trc=trc, c3d=c3d, vmc=vmc, osc=osc,
                      lsl=lsl, rerun=rerun)
    options.update({"rig": rig, "demo.cameras": cameras, "demo.motion": motion, "demo.seconds": seconds,
                    "demo.workdir": workdir, "demo.compare_cameras": _parse_cameras(compare_cameras),
                    "demo.isolate": isolate, "demo.phases": phases, "demo.impair": impair})
    cfg = _configured(config, options, print_config=print_config)
    _check_robot(cfg)
    demo_cfg = demo_config(cfg)    # every setting checked here, before any edge starts
    stop = threading.Event()
    board = StatusBoard()
    with stop_on_signals(stop, signal.SIGINT, signal.SIGTERM) as caught, \
            console_session(board, address=cfg.console.address, serve=cfg.console.serve, table=cfg.console.table,
                            token=cfg.console.token) as session:
        result = run_demo(demo_cfg, stop=stop, progress=session.say, board=board)
    typer.echo(format_report(result.report))
    if cfg.output.report is not None:
        write_report(result.report, cfg.output.report)
    if signal.SIGINT in caught:
        raise typer.Exit(130)
    failed = None if caught else nothing_solved(result.report)
    if failed:     # a run that solved nothing is no success, however cleanly it ended
        typer.echo(f"blobcap-host demo: {failed}", err=True)
        raise typer.Exit(1)


def _parse_cameras(text: str | None) -> tuple[int, ...] | None:
    if not text:
        return None
    try:
        return tuple(int(c) for c in text.split(","))
    except ValueError:
        raise typer.BadParameter(f"{text!r} is not a comma-separated list of camera indices, e.g. 1,2",
                                 param_hint="'--compare-cameras'") from None


@app.command()
def run(
    config: ConfigOpt = None,
    rig: Annotated[Path | None, typer.Option("--rig", metavar="FILE", help="The rig calibration TOML "
                                                                           "(anipose/Pose2Sim).")] = None,
    listen: Annotated[str | None, typer.Option("--listen", metavar="URL", help="Where the edges send: udp://HOST:PORT "
                                                                               "[default: udp://0.0.0.0:5005].")]
    = None,
    frames: FramesOpt = None,
    until_end: Annotated[bool | None, typer.Option(
        "--until-end", help="Stop once every camera's edge has said its stream ended (replayed takes, "
                            "blobcap-edge run --frames).")] = None,
    report: ReportOpt = None,
    fusion: FusionOpt = None,
    height: HeightOpt = None,
    fps: FpsOpt = None,
    console: ConsoleOpt = None,
    console_token: ConsoleTokenOpt = None,
    no_console: NoConsoleOpt = None,
    table: TableOpt = None,
    record: RecordOpt = None,
    bvh: BvhOpt = None,
    csv: CsvOpt = None,
    trc: TrcOpt = None,
    c3d: C3dOpt = None,
    video: VideoOpt = None,
    vmc: VmcOpt = None,
    osc: OscOpt = None,
    lsl: LslOpt = None,
    rerun: RerunOpt = None,
    render: RenderOpt = None,
    robot: RobotOpt = None,
    robot_profile: RobotProfileOpt = None,
    dry_run: DryRunOpt = None,
    robot_torque_off: RobotTorqueOffOpt = None,
    key: KeyOpt = None,
    insecure: InsecureOpt = None,
    adaptive_deadline: AdaptiveDeadlineOpt = None,
    stats_interval: Annotated[float | None, typer.Option(
        "--stats-interval", metavar="S", min=0.1, help="Seconds between stats lines, as on the edge [default: "
                                                       "5].")] = None,
    print_config: PrintConfigOpt = False,
) -> None:
    """Receive blob packets, group the views of each instant, fuse them, solve the body.

    A stats line every few seconds (poses, latency, cameras alive, loss, clock sync). Edges on
    other PCs are synced in band: each edge measures its clock against this host's over the same
    UDP link, and its capture times are converted before grouping. Ctrl-C or SIGTERM stops;
    --until-end stops when every camera's stream has ended; --report writes the latency, pose
    rate, packet counts and clock offsets as JSON. The live console is served
    meanwhile (--console, --no-console) with the live view (--render, drawn only while the console
    is served); on a terminal a status table refreshes below the log. --record DIR logs every
    datagram for `replay`; --bvh / --csv / --trc / --c3d / --video write the poses as they come; --vmc
    / --osc / --lsl / --rerun stream them live (VMC protocol for VSeeFace-like apps, plain OSC, Lab
    Streaming Layer, a Rerun viewer or .rrd file). --robot URL
    --robot-profile FILE relays the pose to a servo robot (host.robot.link: limits, watchdog,
    e-stop by SIGUSR1 or `blobcap-host robot estop`; the robot parks in its safe pose at the end).
    --key FILE lets in only what the rig's edges signed (their --key); without one the host
    listens only on loopback, unless --insecure. --config FILE reads all of this from a host
    config (deploy/host/); the options given override it; --print-config shows the result.
    Under systemd (Type=notify) it reports readiness once listening and pings the watchdog.
    """
    from hal import sdnotify
    from host.compose import run_host, summary, write_report
    from host.robot.link import format_relay

    options = _shared(fusion, height, fps, console, console_token, no_console, table, record, bvh, csv, video, render,
                      robot, robot_profile, dry_run, adaptive_deadline, report, trc=trc, c3d=c3d, vmc=vmc, osc=osc,
                      lsl=lsl, rerun=rerun)
    options.update({"rig": rig, "listen": listen, "frames": frames, "until_end": until_end, "key": key,
                    "insecure": insecure, "robot.torque_off": robot_torque_off,
                    "pipeline.stats_interval_s": stats_interval})
    cfg = _configured(config, options, print_config=print_config)
    _check_robot(cfg)
    stop = threading.Event()
    with stop_on_signals(stop, signal.SIGINT, signal.SIGTERM) as caught, sdnotify.Notifier() as notify:
        result = run_host(cfg, stop=stop, notify=notify if notify.enabled else None)
    data = summary(result.stats, result.latencies_ns, result.receiver,
                   {"sinks": result.sinks, **({} if result.robot is None else {"robot": result.robot})})
    _log_summary(result.stats, data, result.receiver)
    if cfg.output.report is not None:
        write_report(data, cfg.output.report)
    if result.robot is not None:
        logger.info("%s", format_relay(result.robot))
    if signal.SIGINT in caught:
        raise typer.Exit(130)


def _log_summary(stats, data: dict, rstats) -> None:
    logger.info("%d poses; latency p50 %.1f ms; %s", stats.poses, data["latency_ms"]["p50"], rstats.summary())


@key_app.command("new")
def key_new(
    path: Annotated[Path, typer.Argument(metavar="FILE", help="The key file to write (mode 0600).")],
    force: Annotated[bool, typer.Option("--force", help="Replace an existing key (every edge then needs the new "
                                                        "one).")] = False,
) -> None:
    """Make a new rig key: 32 random bytes, readable by you only.

    Give it to the host (run --key FILE) and copy it to every edge PC (blobcap-edge run --key
    FILE), e.g. with scp, keeping its mode 0600. Datagrams not signed with it are refused.
    """
    from hal import auth

    made = auth.make(path, overwrite=force)
    typer.echo(f"rig key {path}: id {made.key_id}; give it to the host (--key) and copy it to every edge")


@app.command()
def replay(
    recording: RecordingArg,
    rate: Annotated[ReplayRate, typer.Option("--rate", help="realtime: paced by the recorded arrival times; max: as "
                                                            "fast as the host can.")] = ReplayRate.REALTIME,
    frames: FramesOpt = None,
    report: ReportOpt = None,
    bvh: BvhOpt = None,
    csv: CsvOpt = None,
    trc: TrcOpt = None,
    c3d: C3dOpt = None,
    video: VideoOpt = None,
) -> None:
    """Run a recording through the same host pipeline: the same grouping, fusion and IK, so the
    same poses (bit-identical). Prints the summary `run` prints (its latency is capture → arrival
    or deadline: the replay's clock is the log's, without processing time); --bvh / --csv /
    --trc / --c3d / --video export the poses."""
    from host.compose import replay as replay_recording
    from host.compose import summary, write_report
    from host.recording.export import ExportPaths, require_video
    from host.recording.record import Recording

    if video is not None:
        require_video()
    rec = Recording.load(recording)
    logger.info("replaying %s: %d datagrams over %.1f s, %d cameras, at %s rate", recording, rec.datagrams,
                rec.duration_ns / 1e9, len(rec.camera_ids), rate.value)
    stop = threading.Event()
    with stop_on_signals(stop, signal.SIGINT, signal.SIGTERM) as caught:
        result = replay_recording(rec, rate=rate.value, export=ExportPaths(bvh=bvh, csv=csv, video=video, trc=trc,
                                                                              c3d=c3d),
                                  stop=stop, frames=frames)
    data = summary(result.loop, result.latencies_ns, result.receiver,
                   {"replay": {"records": result.records, "played": result.records_played,
                               "recorded_s": result.recorded_s, "wall_s": result.wall_s, "rate": rate.value}})
    _log_summary(result.loop, data, result.receiver)
    if report is not None:
        write_report(data, report)
    if signal.SIGINT in caught:
        raise typer.Exit(130)


@app.command("process")
def process_command(
    takes: Annotated[list[Path], typer.Argument(metavar="TAKE_DIR...", help="One take per camera (blobcap-edge "
                                                                         "record), recorded together.")],
    edge_config: Annotated[list[Path] | None, typer.Option(
        "--edge-config", metavar="FILE", help="The edge config of the take at the same position (background, colours, "
                                              "[tracker] view_deg, camera_id); repeat per take [default: each take's "
                                              "edge.toml].")] = None,
    rig: Annotated[Path | None, typer.Option("--rig", metavar="FILE", help="The rig calibration TOML [default: the "
                                                                           "takes' rig.toml, sim takes only].")] = None,
    jobs: Annotated[int | None, typer.Option("--jobs", "-j", min=1, metavar="N",
                                             help="Edge workers at a time [default: one per core].")] = None,
    fps: Annotated[float | None, typer.Option("--fps", min=0.001, help="The rate views are grouped at [default: the "
                                                                       "takes' frame rate].")] = None,
    fusion: FusionOpt = None,
    height: HeightOpt = None,
    config: Annotated[Path | None, typer.Option(
        "--config", metavar="FILE", help="A host config TOML: its [pipeline] settings (fusion, IK, identity, ...) "
                                         "process the takes, as they would run live; the options here override "
                                         "it.")] = None,
    workdir: Annotated[Path | None, typer.Option(
        "--workdir", metavar="DIR", help="Keep the workers' logs and packet logs here [default: a temporary folder, "
                                         "removed].")] = None,
    record: RecordOpt = None,
    bvh: BvhOpt = None,
    csv: CsvOpt = None,
    trc: TrcOpt = None,
    c3d: C3dOpt = None,
    video: VideoOpt = None,
    report: ReportOpt = None,
) -> None:
    """Process every frame of every camera's take into poses, offline, deterministically.

    One blobcap-edge worker per camera (one per core at a time) runs the edge's 2-D perception on
    every frame of its take (replay://TAKE?rate=max); the host groups the views by their recorded
    capture instants and fuses and solves them as live. The same takes give the same poses on any
    machine and core count. Writes --csv / --bvh / --trc / --c3d / --video and --record (a recording that
    `blobcap-host replay` turns into the same poses); progress is shown; Ctrl-C stops cleanly.
    """
    from hal.calibration import Rig
    from hal.cli import Progress
    from hal.errors import ConfigError
    from host.demo.run import write_report
    from host.recording.export import ExportPaths, require_video
    from host.recording.process import CameraTake, ProcessConfig, format_report, rig_from_takes
    from host.recording.process import process as process_takes

    configs = list(edge_config or [])
    if configs and len(configs) != len(takes):
        raise typer.BadParameter(f"{len(takes)} takes but {len(configs)} --edge-config: give each take its edge "
                                 f"config, in the same order", param_hint="'--edge-config'")
    if not configs:
        configs = [Path(t) / "edge.toml" for t in takes]
        missing = [str(c) for c in configs if not c.is_file()]
        if missing:
            raise ConfigError(f"no edge config for {', '.join(missing)}: give --edge-config FILE per take (the "
                              f"camera's blobcap-edge config with its background and colours), or put one there")
    if video is not None:
        require_video()
    cfg = _configured(config, {"pipeline.fusion.method": fusion, "pipeline.height_m": height,
                               "pipeline.receiver.fps": fps})
    rig_model = Rig.load(rig) if rig is not None else rig_from_takes(takes)
    settings = ProcessConfig(host=cfg.pipeline, fps=fps, jobs=jobs, workdir=workdir, record=record,
                             export=ExportPaths(bvh=bvh, csv=csv, video=video, trc=trc, c3d=c3d))
    stop = threading.Event()
    progress = Progress(Path(takes[0]).parent, "processing the takes in")
    with stop_on_signals(stop, signal.SIGINT, signal.SIGTERM) as caught:
        try:
            result = process_takes([CameraTake(t, e) for t, e in zip(takes, configs)], rig_model, settings,
                                   stop=stop, progress=progress)
        finally:
            progress.end()
    typer.echo(format_report(result.report))
    if report is not None:
        write_report(result.report, report)
    if signal.SIGINT in caught:
        raise typer.Exit(130)


@calibrate_app.command("rig")
def calibrate_rig(
    takes: Annotated[list[Path], typer.Argument(metavar="TAKE_DIR...", help="One take per camera (blobcap-edge "
                                                                         "record), recorded together, while a ChArUco "
                                                                         "board is waved where several see it.")],
    board: Annotated[str, typer.Option("--board", metavar="SPEC", help="The waved board: "
                                                                       "charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT] "
                                                                       "(squares; e.g. charuco:5x7:0.15:0.11).")],
    out: Annotated[Path, typer.Option("--out", "-o", metavar="FILE", help="The rig calibration TOML to write "
                                                                          "(anipose/Pose2Sim form).")],
    floor: Annotated[list[Path] | None, typer.Option(
        "--floor", metavar="TAKE_DIR", help="A take of the board lying still on the floor where the world's origin "
                                            "is to be, per camera in the same order (repeat; cameras that do not "
                                            "see it may be left out at the end). Sets z up, metres.")] = None,
    floor_board: Annotated[str | None, typer.Option(
        "--floor-board", metavar="SPEC", help="The floor's board, if another (a floor board is seen at a slant: it "
                                              "needs larger squares) [default: --board].")] = None,
    intrinsics: Annotated[list[Path] | None, typer.Option(
        "--intrinsics", metavar="FILE", help="Each camera's intrinsics (blobcap-edge calibrate intrinsics), in take "
                                             "order, or one rig TOML with a camera per take [default: each take's "
                                             "own views of the board].")] = None,
    keep: Annotated[Path | None, typer.Option(
        "--keep", metavar="RIG", help="A calibrated rig whose cameras stay where they are, except --moved ones; "
                                      "its world is kept (takes in its camera order).")] = None,
    moved: Annotated[list[str] | None, typer.Option("--moved", metavar="NAME", help="With --keep: a camera that "
                                                                                    "moved (name or index; "
                                                                                    "repeat).")] = None,
    every: Annotated[int, typer.Option("--every", min=1, metavar="N", help="Look for the board in every Nth "
                                                                           "frame.")] = 1,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing FILE.")] = False,
) -> None:
    """Calibrate the rig's extrinsics (each camera's position and orientation) from takes.

    Record a take per camera at once (blobcap-edge record; on several PCs with --sync) while a
    ChArUco board is carried through the volume, turned so that neighbouring cameras see it
    together, then a short take with the board lying on the floor at the origin. The board is
    found in every frame, frames of different cameras taken at one instant are paired (views
    where the board moved between two free-running cameras' instants are left out), and a bundle
    adjustment places every camera. Prints each camera's reprojection error and views; Ctrl-C
    while the boards are being found calibrates from the frames read so far.
    """
    from hal.calibration import Rig
    from hal.errors import ConfigError
    from hal.intrinsics import Board
    from hal.rigcal import calibrate_takes
    from hal.take import Take

    if out.exists() and not force:
        raise ConfigError(f"rig file {out}: exists; give --force to replace it")
    if moved and keep is None:
        raise typer.BadParameter("--moved names cameras of the rig given with --keep", param_hint="'--moved'")
    spec = Board.parse(board)
    fspec = Board.parse(floor_board) if floor_board else None
    opened = [Take(t) for t in takes]
    kept = Rig.load(keep) if keep is not None else None
    cams = _intrinsics_for(intrinsics, len(opened))
    moved_idx = [_camera_index(kept, m) for m in (moved or [])] if kept is not None else []
    floors = [Take(t) for t in (floor or [])]
    if len(floors) > len(opened):
        raise typer.BadParameter(f"{len(floors)} --floor takes for {len(opened)} cameras", param_hint="'--floor'")
    stop = threading.Event()
    with stop_on_signals(stop, signal.SIGINT, signal.SIGTERM) as caught:
        report = calibrate_takes(opened, spec, cams, floor_takes=floors, floor_board=fspec, keep=kept,
                                 moved=moved_idx, every=every, stop=stop,
                                 progress=lambda line: typer.echo(line, err=True))
    if caught:
        typer.echo("stopped: calibrated from the frames read so far", err=True)
    sol = report.solution
    for j, cam in enumerate(report.rig):
        c = cam.centre
        typer.echo(f"{cam.name}: {sol.per_camera_views[j]} views, RMS {sol.per_camera_rms_px[j]:.3f} px; at "
                   f"({c[0]:+.3f}, {c[1]:+.3f}, {c[2]:+.3f}) m")
    where = "floor board" if floors else ("the kept rig's world" if kept is not None else
                                          "camera 0's frame (no --floor: z is not up)")
    typer.echo(f"RMS {sol.rms_px:.3f} px over {sol.frames} instants; {sol.dropped} views left out, "
               f"{report.moving} where the board moved between the cameras' instants; world: {where}"
               + (f" (floor board RMS {report.floor_rms_px:.3f} px)" if floors else ""))
    report.rig.dump(out)
    typer.echo(f"written to {out}")
    if not floors and kept is None:
        typer.echo("warning: without --floor the world is camera 0's own frame, not z up; the host needs the floor",
                   err=True)
    if signal.SIGINT in caught:
        raise typer.Exit(130)


def _intrinsics_for(files: list[Path] | None, n: int) -> list:
    """Per take, its camera's intrinsics from --intrinsics (one file each, or one rig of n)."""
    from hal.calibration import Rig
    from hal.errors import ConfigError

    if not files:
        return [None] * n
    rigs = [Rig.load(f) for f in files]
    if len(rigs) == 1 and len(rigs[0]) == n:
        return list(rigs[0])
    if len(rigs) != n or any(len(r) != 1 for r in rigs):
        raise ConfigError(f"--intrinsics: give one one-camera file per take ({n}), or one rig of {n} cameras")
    return [r[0] for r in rigs]


def _camera_index(rig, which: str) -> int:
    from hal.errors import ConfigError

    try:
        cam = rig[int(which)] if which.isdigit() else rig[which]       # an index, a name or a table key
    except (IndexError, KeyError):
        raise ConfigError(f"--moved {which!r}: not a camera of the kept rig ({', '.join(rig.names)})") from None
    return list(rig).index(cam)


@app.command("export")
def export_command(
    recording: RecordingArg,
    bvh: BvhOpt = None,
    csv: CsvOpt = None,
    trc: TrcOpt = None,
    c3d: C3dOpt = None,
    video: VideoOpt = None,
    rrd: Annotated[Path | None, typer.Option(
        "--rrd", metavar="OUT.rrd", help="Write the rig, the 2-D and 3-D blobs and the skeleton as a Rerun "
                                         "recording (open it with `rerun OUT.rrd`; needs rerun-sdk).")] = None,
) -> None:
    """Replay a recording at full speed and write its poses as BVH, CSV, TRC, C3D, Rerun and/or MP4."""
    from host.compose import replay as replay_recording
    from host.recording.export import ExportPaths
    from host.recording.record import Recording

    paths = ExportPaths(bvh=bvh, csv=csv, video=video, trc=trc, c3d=c3d, rrd=rrd)
    if not paths:
        raise typer.BadParameter("give at least one of --bvh, --csv, --trc, --c3d, --rrd, --video")
    rec = Recording.load(recording)
    stop = threading.Event()
    with stop_on_signals(stop, signal.SIGINT, signal.SIGTERM) as caught:
        result = replay_recording(rec, rate="max", export=paths, stop=stop)
    written = ", ".join(str(p) for p in (bvh, csv, trc, c3d, rrd, video) if p is not None)
    typer.echo(f"exported {result.loop.poses} poses from {recording} ({result.recorded_s:.1f} s recorded) to {written}")
    if signal.SIGINT in caught:
        raise typer.Exit(130)


@app.command()
def bench(
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    cameras: Annotated[int | None, typer.Option("--cameras", min=2, max=16, help="Cameras per group [default: 8; "
                                                                                "--process: 4].")] = None,
    frames: Annotated[int | None, typer.Option("--frames", min=10, help="Frames to time [default: 600; --process: "
                                                                        "900 per camera].")] = None,
    render: Annotated[bool, typer.Option(
        "--render", help="Instead: time the renderer at 1280×720 (draw + JPEG, one core), then the fusion loop at "
                         "30 Hz with no renderer, a render thread and a render process (about 40 s).")] = False,
    isolate: Annotated[bool, typer.Option(
        "--isolate", help="Instead: the demo on one machine, then with every edge on its own simulated PC (needs "
                          "root): 3-D error of both and the clock offsets estimated against the true ones.")] = False,
    phases: Annotated[bool, typer.Option(
        "--phases", help="Instead: triggered against free-running cameras (a random phase per camera) on exercise "
                         "and kick: the hands' error ratio and the latency it costs.")] = False,
    seconds: Annotated[float | None, typer.Option("--seconds", min=2.0, help="Length of each demo run (--isolate, "
                                                                             "--phases, --impair) [default: 20; "
                                                                             "--watch: 30 each half].")] = None,
    process: Annotated[bool, typer.Option(
        "--process", help="Instead: make 4 simulated 640×480 takes with blobcap-edge record and time blobcap-host "
                          "process on them: frames/s, real-time factor, per stage, accuracy (a few minutes).")] = False,
    lossy: Annotated[bool, typer.Option("--lossy", help="With --process: Motion-JPEG takes instead of PNG.")] = False,
    suite: Annotated[bool, typer.Option(
        "--suite", help="Instead: the accuracy benchmark, every motion (the built-in ones and the CMU and karate "
                        "clips of ../shared/data) on a 4-camera arc and a 4-camera ring: a table row per clip and "
                        "rig (about 10 minutes).")] = False,
    clips: Annotated[str | None, typer.Option("--clips", metavar="A,B", help="With --suite: only these clips (names as "
                                                                            "in the table).")] = None,
    rigs: Annotated[str, typer.Option("--rigs", metavar="arc,ring", help="With --suite: the rigs.")] = "arc,ring",
    max_seconds: Annotated[float | None, typer.Option("--max-seconds", min=1.0, metavar="S",
                                                      help="With --suite: cut every clip to S seconds.")] = None,
    live: Annotated[bool, typer.Option("--live", help="With --suite: also run every clip live, as the demo does "
                                                      "(edge processes, UDP, the host's corrections back to the "
                                                      "edges), scored the same way, a row under each (adds the "
                                                      "clips' length and a set-up per clip).")] = False,
    tape: Annotated[bool, typer.Option("--tape", help="With --suite: also fuse every clip with the performer's own "
                                                      "proportions (as a tape measure gives them, [pipeline.body]), a "
                                                      "row under each.")] = False,
    flood: Annotated[str | None, typer.Option(
        "--flood", metavar="garbage|forged", help="Instead: the demo while one sender floods the host's port at "
                                                  "--flood-rate datagrams/s for 5 s: pose rate before, during, "
                                                  "after, cameras declared dead.")] = None,
    flood_rate: Annotated[int, typer.Option("--flood-rate", min=1, metavar="N")] = 50_000,
    impair: Annotated[bool, typer.Option(
        "--impair", help="Instead: the demo through an impairment relay (none; 10 % loss; 30 % loss + 5 % duplicates "
                         "+ 5 % reordered; 1 % corrupted): pose rate, hands' error, latency, each against none "
                         "(--seconds each).")] = False,
    auth: Annotated[bool, typer.Option("--auth", help="Instead: µs per packet to sign and to verify with the rig "
                                                      "key.")] = False,
    watch: Annotated[bool, typer.Option(
        "--watch", help="Instead: the demo unwatched, then watched by a viewer without a browser, by headless "
                        "Chromium drawing the console's 3-D view and by the host's rendered view: host CPU watched "
                        "against the same run unwatched, browser CPU, bytes per pose, latency (--seconds each half, "
                        "default 30; --repeat; needs chromium).")] = False,
    repeat: Annotated[int, typer.Option("--repeat", min=1, max=20, help="With --watch: runs a view, interleaved "
                                                                       "(medians).")] = 1,
    views: Annotated[str | None, typer.Option(
        "--views", metavar="A,B", help="With --watch: only these of client, 3d, rendered (and the unwatched "
                                       "control).")] = None,
    demo_args: Annotated[str | None, typer.Option(
        "--demo-args", metavar="ARGS", help="With --watch: more options for each demo run, e.g. \"--motion turn "
                                            "--isolate\" (one string).")] = None,
    sinks: Annotated[bool, typer.Option(
        "--sinks", help="Instead: each stream and file out (VMC, OSC, LSL, Rerun, BVH, CSV, TRC, C3D) alone, CPU ms a pose "
                        "on its thread and what the pose loop pays to hand it over; then the loop free-running with "
                        "none and with every sink (--frames poses, default 900).")] = False,
    oracle: Annotated[bool, typer.Option(
        "--oracle", help="Instead: the elbows' and knees' error on every suite clip from perfect blobs and the true "
                         "heading, with the model's proportions and with the performer's own (a few seconds).")] = False,
) -> None:
    """Time the host's per-frame work: fusion plus IK for 6 blobs from N cameras (median µs).

    With --render: the live view's cost, frame time and what it adds to each pose's latency.
    With --isolate or --phases: whole demo runs compared (a few minutes)."""
    say = lambda text: typer.echo(text, err=True)  # noqa: E731
    if flood is not None:
        from host.bench import flood as flood_bench

        r = flood_bench.flood(rate=flood_rate, kind=flood, say=say)
        typer.echo(json.dumps(r, sort_keys=True, default=float) if as_json else flood_bench.format_flood(r))
        return
    if impair:
        from host.bench import impair as impair_bench

        r = impair_bench.impair(seconds=seconds or 20.0, say=say)
        typer.echo(json.dumps(r, sort_keys=True, default=float) if as_json else impair_bench.format_table(r))
        return
    if oracle:
        from host.bench import oracle as oracle_study

        rows = oracle_study.study(clips=[c.strip() for c in clips.split(",")] if clips else None, say=say)
        typer.echo(json.dumps(rows, sort_keys=True) if as_json else oracle_study.format_table(rows))
        return
    if watch:
        from host.bench import watch as watch_bench

        import shlex

        try:
            r = watch_bench.watch(seconds=seconds or 30.0, repeat=repeat, say=say,
                                  demo_args=shlex.split(demo_args) if demo_args else (),
                                  views=[v.strip() for v in views.split(",")] if views else watch_bench.MODES)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="'--views'") from None
        typer.echo(json.dumps(r, sort_keys=True, default=float) if as_json else watch_bench.format_table(r))
        return
    if sinks:
        from host.bench import sinks as sinks_bench

        r = sinks_bench.bench(frames=frames or 900, cameras=cameras or 4, say=say)
        typer.echo(json.dumps(r, sort_keys=True, default=float) if as_json else sinks_bench.format_table(r))
        return
    if auth:
        from host.bench import flood as flood_bench

        r = flood_bench.auth_cost()
        typer.echo(json.dumps(r, sort_keys=True) if as_json else flood_bench.format_auth(r))
        return
    if live and not suite:
        raise typer.BadParameter("--live runs the suite's clips live: give it with --suite", param_hint="'--live'")
    if tape and not suite:
        raise typer.BadParameter("--tape fuses the suite's clips with the performers' proportions: give it with --suite",
                                 param_hint="'--tape'")
    if suite:
        from host.bench import suite as motion_suite

        result = motion_suite.run(clips=[c.strip() for c in clips.split(",")] if clips else None,
                                  rigs=[r.strip() for r in rigs.split(",") if r.strip()], max_seconds=max_seconds,
                                  say=lambda text: typer.echo(text, err=True), live=live, tape=tape)
        typer.echo(json.dumps(result, sort_keys=True, default=float) if as_json else motion_suite.format_table(result))
        return
    if process:
        from host.bench import process as process_bench

        r = process_bench.bench(frames=frames or 900, cameras=cameras or 4, lossless=not lossy,
                                say=lambda text: typer.echo(text, err=True))
        typer.echo(json.dumps(r, sort_keys=True, default=float) if as_json else process_bench.format_bench(r))
        return
    cameras, frames = cameras or 8, frames or 600
    if isolate or phases:
        from host.bench import demo as demo_bench

        result = {**(demo_bench.isolate(seconds or 20.0, say=say) if isolate else {}),
                  **(demo_bench.phases(seconds or 20.0, say=say) if phases else {})}
        typer.echo(json.dumps(result, sort_keys=True, default=float) if as_json else demo_bench.format_table(result))
        return
    if render:
        from host.bench import render as render_bench

        drawn = render_bench.draw_bench(min(frames, 300))
        typer.echo(f"timing the fusion loop with and without the renderer ({cameras} cameras) ...", err=True)
        loop = render_bench.loop_bench(cameras=cameras)
        if as_json:
            typer.echo(json.dumps({"render": drawn, "loop": loop}, sort_keys=True))
        else:
            typer.echo(render_bench.format_draw(drawn) + "\n" + render_bench.format_loop(loop))
        return
    from host.bench import pipeline as host_bench

    result = host_bench.run(cameras=cameras, frames=frames)
    typer.echo(json.dumps(result, sort_keys=True) if as_json else host_bench.format_table(result))


@app.command()
def swivel(
    data: Annotated[Path | None, typer.Option(
        "--data", metavar="DIR", help="The shared real-data folder [default: $BLOBCAP_SHARED_DATA, else the first "
                                      "shared/data from the current folder upwards].")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
) -> None:
    """The swivel study (paper 5.1(b)) on real mocap: elbow / knee errors of the two-link IK.

    Per real arm and leg (CMU BVH 14_14, 131_01, the karate punch and front-kick clips, the Vicon
    upper-limb markers) it compares the per-frame searched swivel (closed form: the elbow
    circle's nearest point) with the default and the best single constant swivel, and reports how
    continuous the searched swivel is. With --json stdout holds exactly one JSON object.
    """
    from host.bench import swivel as study

    result = study.run_study(data if data is not None else study.default_data_dir())
    typer.echo(json.dumps(result, sort_keys=True) if as_json else study.format_table(result))


def main() -> None:
    run_app(app, "blobcap-host")


if __name__ == "__main__":
    main()
