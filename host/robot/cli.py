# SPDX-License-Identifier: MIT
"""``blobcap-host robot``: the robot relay's commands (thin adapters over `host.robot.link`).

    blobcap-host robot ping  --robot URL [--robot-profile FILE|NAME]
    blobcap-host robot pose  --robot URL [--robot-profile FILE|NAME] --joint NAME=DEG [--joint ...] [--seconds S]
    blobcap-host robot sim   [--robot-profile FILE|NAME]
    blobcap-host robot estop [--release] [--control PATH]
    blobcap-host robot bench [--json] [--frames N]

``run`` and ``demo`` relay live with ``--robot URL --robot-profile FILE [--dry-run]`` (``demo
--robot sim`` starts the simulated robot itself): the options below, read into `host.config.RobotOptions`.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Annotated

import typer

from hal.errors import ConfigError, DeviceTimeout
from host.robot.retarget import DEFAULT_PROFILE

robot_app = typer.Typer(help="The robot relay: ping servos, pose the robot, simulate one, e-stop, benchmark.",
                        no_args_is_help=True, add_completion=False, rich_markup_mode=None)


PortOpt = Annotated[str, typer.Option("--robot", metavar="URL", help="The servo bus: a device path "
                                      "(/dev/ttyUSB0, the simulated robot's /dev/pts/N) or a pyserial URL.")]
ProfileOpt = Annotated[Path, typer.Option("--robot-profile", metavar="FILE|NAME", help="The robot profile TOML "
                                          "or a built-in one's name (deploy/robots/ links to them).")]
ControlOpt = Annotated[Path | None, typer.Option("--control", metavar="PATH", help="The running link's e-stop "
                                                 "socket [default: $XDG_RUNTIME_DIR/blobcap-robot-UID.sock].")]


@robot_app.command("ping")
def ping(port: PortOpt, profile: ProfileOpt = Path(DEFAULT_PROFILE),
         timeout: Annotated[float, typer.Option("--timeout", metavar="S", help="Reply timeout per servo.")] = 0.05,
         ) -> None:
    """Ping every servo of the profile: one line each; exit code 1 naming the ones that do not answer."""
    from host.robot.retarget import load_profile
    from host.robot.link import open_robot_bus

    prof = load_profile(profile)
    missing = []
    with open_robot_bus(prof, port, timeout_s=timeout) as bus:
        for s in prof.servos:
            try:
                info = bus.ping(s.id)
            except DeviceTimeout:
                missing.append(s.id)
                typer.echo(f"servo {s.id:>3} {s.name:<14} no answer")
                continue
            what = info.model or "answers"
            fw = f", firmware {info.firmware}" if info.firmware is not None else ""
            alert = "  HARDWARE ALERT" if info.alert else ""
            typer.echo(f"servo {s.id:>3} {s.name:<14} {what}{fw}{alert}")
    if missing:
        raise DeviceTimeout(f"servo {', '.join(map(str, missing))} of {profile} did not answer on {port} "
                            f"({len(prof.servos) - len(missing)} of {len(prof.servos)} did)")
    typer.echo(f"all {len(prof.servos)} servos answer on {port} ({prof.protocol}, {prof.baudrate} baud)")


def _parse_joints(prof, joints: list[str]) -> dict[str, float]:
    import math

    out = {}
    for text in joints:
        name, eq, value = text.partition("=")
        if not eq:
            raise typer.BadParameter(f"--joint {text!r}: expected NAME=DEG, e.g. r_sho_pitch=20")
        try:
            k = prof.index(name.strip())
        except KeyError as exc:
            raise typer.BadParameter(str(exc).strip("'\"")) from None
        try:
            deg = float(value)
        except ValueError:
            raise typer.BadParameter(f"--joint {text!r}: {value!r} is not a number of degrees") from None
        s = prof.servos[k]
        if not s.min_deg <= deg <= s.max_deg:
            raise typer.BadParameter(f"--joint {text!r}: outside {s.name}'s limits {s.min_deg:g}..{s.max_deg:g}° "
                                     f"(servo frame, {prof.source})")
        out[s.name] = math.radians(deg)
    return out


@robot_app.command("pose")
def pose(port: PortOpt,
         joint: Annotated[list[str], typer.Option("--joint", metavar="NAME=DEG", help="A servo (by its profile "
                                                  "name) and its angle in degrees, servo frame; repeat. Servos "
                                                  "not named stay where they are.")],
         profile: ProfileOpt = Path(DEFAULT_PROFILE),
         seconds: Annotated[float | None, typer.Option("--seconds", metavar="S", help="Hold for S seconds after "
                                                       "arriving, then exit [default: until Ctrl-C].")] = None,
         control: ControlOpt = None,
         ) -> None:
    """Ramp the robot slowly (ramp_speed_dps) from where it is to the given servo angles, and hold.

    The limits, the velocity limit and the start-up ramp of a live relay apply. On exit the robot
    keeps holding the pose (torque stays on). SIGUSR1 or `robot estop` freezes it meanwhile.
    """
    from host.robot.retarget import SafetyState, load_profile
    from host.robot.link import ControlServer, RobotLink, estop_on_signal, open_robot_bus

    prof = load_profile(profile)
    targets = _parse_joints(prof, joint)
    first = [open_robot_bus(prof, port)]
    link = RobotLink(prof, lambda: first.pop() if first else open_robot_bus(prof, port), port=port)
    link.hold_pose(targets)
    stop = threading.Event()
    from hal.cli import stop_on_signals

    with stop_on_signals(stop, signal.SIGINT, signal.SIGTERM) as caught, link, ControlServer(link, control), \
            estop_on_signal(link):
        arrived_at = None
        while not stop.is_set():
            st = link.state()
            if arrived_at is None and link.governor.state is SafetyState.ENGAGED:
                arrived_at = time.monotonic()
                where = ", ".join(f"{n}={v['command_deg']:g}°" for n, v in st["servos"].items() if n in targets)
                typer.echo(f"arrived: {where}; holding" + (" (Ctrl-C to exit)" if seconds is None else ""), err=True)
            if st["last_error"] and st["link"] != "connected":
                typer.echo(f"robot link: {st['last_error']}", err=True)
            if arrived_at is not None and seconds is not None and time.monotonic() - arrived_at >= seconds:
                break
            stop.wait(0.1)
    st = link.summary()
    if arrived_at is None:
        typer.echo("stopped before arriving; holding where it was last commanded", err=True)
    else:
        typer.echo(f"held: {st['commands']} command frames at {st['commands_per_s']:.0f}/s, {st['errors']} errors, "
                   f"safety {st['safety']}; the robot keeps holding (torque on)")
    if signal.SIGINT in caught:
        raise typer.Exit(130)


@robot_app.command("sim")
def sim(profile: Annotated[Path, typer.Option("--robot-profile", metavar="FILE|NAME", help="The robot profile "
                                               "TOML or a built-in one's name.")]
        = Path(DEFAULT_PROFILE),
        seconds: Annotated[float | None, typer.Option("--seconds", metavar="S", help="Run S seconds [default: "
                                                      "until Ctrl-C].")] = None,
        ) -> None:
    """Simulate the profile's robot on a pseudo-terminal and show its joints until Ctrl-C.

    Prints the device path (give it to --robot), then a table of every servo
    (goal, present position, angle, torque) refreshed in place on a terminal, every 2 s otherwise.
    """
    from host.robot.retarget import load_profile
    from host.robot.simulated import format_sim_table, start_sim

    prof = load_profile(profile)
    device = start_sim(prof)
    typer.echo(device.port)
    sys.stdout.flush()
    tty = sys.stderr.isatty()
    stop = threading.Event()
    from hal.cli import stop_on_signals

    t_end = None if seconds is None else time.monotonic() + seconds
    shown = 0
    with device, stop_on_signals(stop, signal.SIGINT, signal.SIGTERM) as caught:
        typer.echo(f"simulated {prof.name}: {len(prof.servos)} servos ({prof.protocol}) on {device.port}; "
                   f"Ctrl-C to stop", err=True)
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            st = device.sim.stats
            table = format_sim_table(prof, device.snapshot(),
                                     header=f"{device.port}  {st.packets} packets, {st.bad_checksum} bad checksums, "
                                            f"{st.protocol_errors} protocol errors")
            if tty:
                up = f"\x1b[{shown}F" if shown else ""
                sys.stderr.write(up + "\n".join(f"{line}\x1b[K" for line in table.splitlines()) + "\n")
                shown = table.count("\n") + 1
            else:
                sys.stderr.write(table + "\n\n")
            sys.stderr.flush()
            stop.wait(0.2 if tty else 2.0)
    if signal.SIGINT in caught:
        raise typer.Exit(130)


@robot_app.command("estop")
def estop(release: Annotated[bool, typer.Option("--release", help="Release the e-stop instead: the robot holds, "
                                                "then ramps slowly back to the operator.")] = False,
          control: ControlOpt = None) -> None:
    """E-stop the running robot link (hold position), through its local socket. SIGUSR1 to the
    running blobcap-host process does the same."""
    from host.robot.link import send_control

    reply = send_control("release" if release else "estop", control)
    if not reply.get("ok"):
        raise ConfigError(f"robot link refused: {reply.get('error')}")
    st = reply["state"]
    typer.echo(f"robot {'released' if release else 'e-stopped'}: link {st['link']}, safety {st['safety']}, "
               f"port {st['port']}")


@robot_app.command("bench")
def bench(as_json: Annotated[bool, typer.Option("--json", help="One JSON object instead of a table.")] = False,
          frames: Annotated[int, typer.Option("--frames", min=100, help="Frames to time.")] = 3000) -> None:
    """Time the relay: Sync Write frames/s for 20 Dynamixel servos (software side, wire time
    computed for 1 Mbit/s) and pose → bytes written (retarget + filter + limits + encode + write)."""
    from host.bench import robot as robot_bench

    result = robot_bench.run(frames=frames)
    typer.echo(json.dumps(result, sort_keys=True) if as_json else robot_bench.format_table(result))


# -- what `run` and `demo` share ------------------------------------------------------------------

RobotOpt = Annotated[str | None, typer.Option("--robot", metavar="URL", help="Relay the pose to a robot on this "
                                              "serial port (device path or pyserial URL; 'sim': a simulated "
                                              "robot on a pseudo-terminal).")]
RobotProfileOpt = Annotated[Path | None, typer.Option("--robot-profile", metavar="FILE|NAME", help="The robot profile "
                                                      "TOML or a built-in profile's name [default: op3-xm430].")]
DryRunOpt = Annotated[bool | None, typer.Option("--dry-run", help="With --robot: log the command frames (hex) instead of "
                                         "opening the port.")]
RobotTorqueOffOpt = Annotated[bool | None, typer.Option("--robot-torque-off", help="At the end, after parking the robot "
                                                 "in its safe pose, switch its torque off.")]
