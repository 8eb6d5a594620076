# SPDX-License-Identifier: MIT
"""blobcap-edge: the command run on each camera PC.

    blobcap-edge background capture --camera URL --frames 30 --out cam0-background.npz
    blobcap-edge colours learn --take TAKE --out colours.toml       (or --image IMG --region ...)
    blobcap-edge run --config edge-cam0.toml                        (or --camera ... --host ...)
    blobcap-edge config from-rig RIG.toml --host udp://HOST:5005 --out DIR   (one edge config per camera)
    blobcap-edge record | bench | devices list

Each command is an adapter: parse options, load files, open devices through `hal`, call one
library function. Known errors are `HalError`s and become one line and exit code 1 in
`hal.cli.run_app`.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from hal.cli import Progress as _Progress
from hal.cli import devices, make_app, run_app, stop_on_signals
from hal.cli import stop_on_ctrl_c as _stop_on_ctrl_c

if TYPE_CHECKING:
    import numpy as np

    from hal.camera import Camera

app = make_app("blobcap edge agent: one camera's capture and 2-D blob extraction.")
app.add_typer(devices, name="devices")


def _camera_url(url: str | None) -> str | None:
    """The camera URL's scheme and options checked as the command line is parsed, before anything
    opens: a typo is one line naming the URL and the option (BadURL), not a later failure."""
    if url is not None:
        from hal.camera import parse_camera_url

        parse_camera_url(url)
    return url


CameraOpt = Annotated[str, typer.Option("--camera", "-c", metavar="URL", callback=_camera_url,
                                        help="Camera URL, e.g. 'sim://?camera=0' (see: devices list).")]
KeyOpt = Annotated[Path | None, typer.Option(
    "--key", metavar="FILE", help="The rig key (from: blobcap-host key new): sign every datagram to the host and "
                                  "take only its signed answers. Needed when the host has one.")]
# N >= 1, as the host's: 0 frames would record an empty take or start an agent that sends nothing.
FramesOpt = Annotated[int | None, typer.Option("--frames", "-n", min=1, metavar="N",
                                                  help="Stop after N frames (default: at the end or on Ctrl-C).")]


@app.command()
def record(
    camera: CameraOpt,
    out: Annotated[Path, typer.Option("--out", "-o", metavar="DIR", help="Take directory to write.")],
    frames: FramesOpt = None,
    lossless: Annotated[bool, typer.Option("--lossless/--lossy",
                                           help="PNG per frame (exact), or a Motion-JPEG AVI (smaller).")] = True,
    force: Annotated[bool, typer.Option("--force", help="Replace the take already in DIR.")] = False,
    png_level: Annotated[int, typer.Option(
        "--png-level", min=0, max=9, metavar="L", help="PNG compression of the frames: 0 stores them (fastest to "
                                                       "record and replay, ~0.9 MB a 640×480 frame), 9 is smallest "
                                                       "(slowest: level 1 already takes ~30 ms a frame).")] = 0,
    sync: Annotated[str | None, typer.Option(
        "--sync", metavar="URL", help="Also stamp every frame on this host's clock (udp://HOST:PORT of a running "
                                      "blobcap-host), so takes recorded on several PCs replay on one timeline.")] = None,
    camera_id: Annotated[int, typer.Option("--camera-id", min=0, max=65535, metavar="N",
                                           help="This camera's index in the rig (with --sync).")] = 0,
    key: KeyOpt = None,
) -> None:
    """Record a camera to a take directory.

    A take holds the frames with their seq numbers and capture timestamps, and for sim:// cameras
    the rig and the ground truth; replay it with --camera replay://DIR. Takes recorded on one PC
    share its clock and replay in step; on several PCs, give each recorder --sync with the host's
    address (a running blobcap-host answers clock sync) so that they share the host's. Ctrl-C
    stops cleanly and leaves a valid take.
    """
    from hal.camera import open_camera
    from hal.take import record as record_take

    stop = threading.Event()
    progress = _Progress(out)
    with _synced(sync, camera_id, key) as clock_sync, open_camera(camera) as cam, _stop_on_ctrl_c(stop):
        host_time = host_timeline = None
        if clock_sync is not None:
            host_time, host_timeline = clock_sync.to_host, clock_sync.host_timeline()
        try:
            info = record_take(cam, out, frames, lossless=lossless, force=force, stop=stop, progress=progress,
                               host_time=host_time, host_timeline=host_timeline or "", png_level=png_level)
        finally:
            progress.end()
    if info.ended == "stopped":
        typer.echo(f"blobcap-edge: stopped by Ctrl-C after {info.frames} frames; {out} is a valid take", err=True)
        raise typer.Exit(130)
    reason = "; the source ended" if info.ended == "end of stream" else ""
    typer.echo(f"recorded {info.frames} frames {info.size[0]}×{info.size[1]} to {out}{reason}", err=True)


def signed(sender: Any, key: Path | None) -> Any:
    """`sender`, signing with the rig key in file `key` (None: as it is). Raises ConfigError for a
    key file that is missing, open to others or malformed (closing `sender`)."""
    if key is None:
        return sender
    from hal import auth
    from hal.link import SignedSender

    try:
        return SignedSender(sender, auth.load(key))
    except BaseException:
        sender.close()
        raise


@contextlib.contextmanager
def _synced(url: str | None, camera_id: int, key: Path | None = None) -> Iterator[Any]:
    """A running clock sync with the host at `url` (None: none), synced before it is handed out."""
    if url is None:
        yield None
        return
    from hal.clocksync import SyncClient
    from hal.errors import DeviceError
    from hal.link import open_sender

    with signed(open_sender(url), key) as link, SyncClient(link, camera_id) as client:
        if not client.wait_synced(timeout_s=5.0):
            raise DeviceError(f"--sync {url}: no clock-sync reply in 5 s; start blobcap-host there first (it "
                              f"answers clock sync on its --listen address), and let UDP from it reach this PC")
        yield client


# -- run --------------------------------------------------------------------------------------

@app.command()
def run(
    config_file: Annotated[Path | None, typer.Option(
        "--config", metavar="FILE", help="Edge config TOML (e.g. deploy/edge/edge-cam0.toml); options below override it.")] = None,
    camera: Annotated[str | None, typer.Option(
        "--camera", "-c", metavar="URL", help="Camera URL, e.g. 'sim://?camera=0' (see: devices list).")] = None,
    camera_id: Annotated[int | None, typer.Option(
        "--camera-id", min=0, max=65535, metavar="N", help="This camera's index in the rig, sent in every packet.")] = None,
    host: Annotated[str | None, typer.Option(
        "--host", metavar="URL", help="Where to send the blob packets: udp://HOST:PORT.")] = None,
    background: Annotated[Path | None, typer.Option(
        "--background", metavar="FILE", help="Background model (from: background capture).")] = None,
    colours: Annotated[Path | None, typer.Option(
        "--colours", metavar="FILE", help="Colour model (from: colours learn).")] = None,
    processing_size: Annotated[str | None, typer.Option(
        "--processing-size", metavar="WxH", help="Resolution 2DPM works at [default: the camera's aspect at about 320x240's area].")] = None,
    calibrated_size: Annotated[str | None, typer.Option(
        "--calibrated-size", metavar="WxH",
        help="Image size of the rig calibration: the pixel frame of the centroids sent [default: the camera's frame size].")] = None,
    stats_interval_s: Annotated[float | None, typer.Option(
        "--stats-interval", min=0.001, metavar="S", help="Seconds between stats lines [default: 5].")] = None,
    frames: FramesOpt = None,
    key: KeyOpt = None,
) -> None:
    """Run the edge agent: capture, extract the six blobs, send one packet per frame to the host.

    Settings come from --config FILE, then the options (options win); camera, camera id, host,
    background and colours must be given one way or the other. A stats line (fps, median ms per
    stage, drops, send errors, camera reopens) is logged every few seconds and a summary at the
    end. A failing camera is reopened with backoff; an unreachable host only counts send errors.
    SIGTERM stops cleanly with exit code 0 (systemctl stop), Ctrl-C with 130.
    """
    from edge import agent
    from edge.background import load_background
    from edge.colour import load_colours
    from edge.config import EdgeConfig, load_config, override
    from hal.camera import open_camera
    from hal.clock import SystemClock
    from hal.link import open_sender
    from hal.sdnotify import Notifier

    # Sizes stay "WxH" text here: EdgeConfig parses them (and names them when they are bad).
    config = override(load_config(config_file) if config_file else EdgeConfig(), camera=camera, camera_id=camera_id,
                      host=host, background=background, colours=colours, processing_size=processing_size,
                      calibrated_size=calibrated_size, stats_interval_s=stats_interval_s, key=key).require()
    background_model = _load(load_background, config.background,
                             f"blobcap-edge background capture --camera '{config.camera}' --out {config.background}")
    colour_model = _load(load_colours, config.colours, f"blobcap-edge colours learn ... --out {config.colours}")
    clock, stop = SystemClock(), threading.Event()
    # One OpenCV thread: 2DPM's images are too small to gain from more, and several agents
    # often share a PC; spare threads would only contend with each other and add latency.
    import cv2
    cv2.setNumThreads(1)
    from hal.clocksync import SyncClient

    with signed(open_sender(config.host, clock=clock), config.key) as sender, contextlib.ExitStack() as closing:
        # Clock sync: the host converts capture times with it, and a camera whose frames are
        # placed on the host's timeline (a shared sim start, a replay) maps instants through it.
        sync = SyncClient(sender, config.camera_id, clock=clock) if getattr(sender, "two_way", False) else None
        cam = open_camera(config.camera, clock=clock, timeline=sync)
        closing.callback(cam.close)  # the agent closes it too; closing twice is harmless
        perception = agent.prepare_perception(background_model, colour_model, config, cam.size, config.camera)
        if sync is not None:
            closing.enter_context(sync)
            # A few ms on a LAN, before the first frame: otherwise a camera on the host's timeline
            # would start off by the clock offset. A host that does not answer costs this wait
            # (and the client's warning), and capture times stay this PC's.
            sync.wait_synced(timeout_s=3.0)
        setup = None
        if sync is not None:
            # The console's set-up (edge.setup): requests come on the same link, signed as the rest.
            from edge.setup import EdgeSetup

            size = tuple(cam.size)
            setup = closing.enter_context(EdgeSetup(
                sender.send, config.camera_id, sync.epoch, background_model, colour_model, perception, size,
                lambda bg, col: agent.prepare_perception(bg, col, config, size, config.camera), clock,
                paths=(config.background, config.colours)))
            sync.on_setup = setup.handle
        # Under a Type=notify unit: readiness, status and watchdog (a no-op without $NOTIFY_SOCKET).
        notifier = closing.enter_context(Notifier())
        with stop_on_signals(stop, signal.SIGINT, signal.SIGTERM) as caught:
            agent.run(lambda: open_camera(config.camera, clock=clock, timeline=sync), sender, perception, config,
                      clock=clock, camera=cam, frames=frames, stop=stop, sync=sync, notifier=notifier, setup=setup)
    if signal.SIGINT in caught:
        raise typer.Exit(130)


def _load(loader: Callable[[Path], Any], path: Path, command: str) -> Any:
    """`loader(path)`, its ConfigError (which names the file) also naming the command that makes one."""
    from hal.errors import ConfigError

    try:
        return loader(path)
    except ConfigError as exc:
        raise ConfigError(f"{exc} (to make one: {command})") from exc


# -- background -------------------------------------------------------------------------------

background_app = typer.Typer(help="Background models: the empty scene, per camera.", no_args_is_help=True,
                             add_completion=False, rich_markup_mode=None)
app.add_typer(background_app, name="background")


@background_app.command("capture")
def background_capture(
    camera: CameraOpt,
    out: Annotated[Path, typer.Option("--out", "-o", metavar="FILE", help="Background model to write (.npz).")],
    frames: Annotated[int, typer.Option("--frames", "-n", min=2, metavar="K",
                                        help="Frames to build it from.")] = 30,
    occupied: Annotated[bool, typer.Option(
        "--occupied", help="The performer is in view: model each pixel from the frames in which it showed the "
                           "background (the performer must move about); pixels never seen empty are reported.")] = False,
    every: Annotated[int | None, typer.Option("--every", min=1, metavar="N", help="Use every Nth frame (with --occupied, "
                                                                           "spread the frames over the performer's "
                                                                           "moves) [default: 1; 10 with "
                                                                           "--occupied].")] = None,
    colours: Annotated[Path | None, typer.Option(
        "--colours", metavar="FILE", help="With --occupied: the performer's colour model; pixels near the "
                                          "performer whose background one of its classes takes are reported as "
                                          "doubtful (a body part that stood still).")] = None,
) -> None:
    """Capture the background model: of the empty scene, or with the performer moving in it.

    Capture at the camera's full frame size, with the URL the agent will use: the model must
    match the frames the agent reads. For the simulator use the empty room, e.g.
    --camera 'sim://?camera=0&performer=off'. A scene that changed while it was averaged
    (someone walked through) is reported. With --occupied the performer may stay in view: each
    pixel is modelled from the frames where it showed the background, and where it never did
    (a part of the performer that stood still) every pixel counts as foreground and the colour
    classes alone decide; the command says how much of the image that is and where. Ctrl-C
    aborts and writes nothing.
    """
    from edge.background import build_background, build_background_occupied, capture_warnings, save_background
    from hal.camera import open_camera

    if colours is not None and not occupied:
        raise typer.BadParameter("--colours checks an --occupied background", param_hint="'--colours'")
    step = every or (10 if occupied else 1)
    looks = None
    if colours is not None:
        from edge.colour import classify, load_colours

        colour_model = load_colours(colours)
        looks = lambda image: classify(colour_model, image) > 0  # noqa: E731
    progress = _Progress(out, "capturing background")
    stop = threading.Event()
    doubtful = None
    # Its own handlers, as `record` and `run` have: Ctrl-C (or a service manager's SIGTERM) ends
    # the capture between frames, also when the shell started this with SIGINT ignored.
    with stop_on_signals(stop, signal.SIGINT, signal.SIGTERM) as caught:
        with open_camera(camera) as cam:
            try:
                images = _images(cam, frames, progress, stop, every=step)
                if occupied:
                    result = build_background_occupied(images, camera=camera, looks_like_performer=looks)
                    model, doubtful = result.model, result.doubtful
                else:
                    model = build_background(images, camera=camera)
            except Exception:
                if not caught:      # too few frames because it was stopped is not an error
                    raise
            finally:
                progress.end()
    if caught:
        typer.echo(f"blobcap-edge: stopped by {'Ctrl-C' if signal.SIGINT in caught else 'SIGTERM'}; nothing "
                   f"written to {out}", err=True)
        raise typer.Exit(130 if signal.SIGINT in caught else 143)
    save_background(model, out)  # atomically: a crash or Ctrl-C now leaves no half file
    typer.echo(f"background of {model.frames} frames {model.size[0]}×{model.size[1]} from {camera} "
               f"written to {out}", err=True)
    for line in capture_warnings(model, doubtful, occupied=occupied):
        typer.echo(f"warning: {line}", err=True)


def _images(cam: Camera, frames: int, progress: _Progress, stop: threading.Event | None = None, every: int = 1
            ) -> Iterator[np.ndarray]:
    """`frames` images from `cam`, every `every`-th frame read."""
    from hal.errors import EndOfStream

    for done in range(1, frames + 1):
        for _ in range(every - 1):
            if stop is not None and stop.is_set():
                return
            try:
                cam.read()
            except EndOfStream:
                return
        if stop is not None and stop.is_set():
            return
        try:
            yield cam.read().image
        except EndOfStream:
            return
        progress(done, frames)


# -- colours ----------------------------------------------------------------------------------

colours_app = typer.Typer(help="Colour models: skin, shirt and socks, learned from example pixels.",
                          no_args_is_help=True, add_completion=False, rich_markup_mode=None)
app.add_typer(colours_app, name="colours")


@colours_app.command("learn")
def colours_learn(
    out: Annotated[Path, typer.Option("--out", "-o", metavar="FILE", help="Colour model to write.")],
    take: Annotated[Path | None, typer.Option(
        "--take", metavar="DIR", help="A recorded sim:// take: learn from its ground-truth label images.")] = None,
    image: Annotated[list[Path] | None, typer.Option(
        "--image", "-i", metavar="IMG", help="An image to cut regions from (repeatable; counted from 0).")] = None,
    region: Annotated[list[str] | None, typer.Option(
        "--region", "-r", metavar="CLASS=x,y,w,h[@N]",
        help="Pixels of CLASS (the tracker's classes: skin, shirt, sock, trousers) in the rectangle at x,y "
             "(top-left, px) of w×h px, in every --image, or with @N only in the N-th --image (from 0). "
             "Repeatable.")] = None,
    point: Annotated[list[str] | None, typer.Option(
        "--point", "-p", metavar="CLASS=x,y[@N]",
        help="Pixels of CLASS in the patch a click at x,y points at: the pixels connected to it of its colour "
             "(its shading followed, another colour's edge not crossed; within 60 px), in every --image or "
             "only the N-th. Repeatable.")] = None,
    blob: Annotated[list[str] | None, typer.Option(
        "--blob", "-b", metavar="CLASS=BLOB", help="The blob CLASS makes: head, hands, feet or torso (e.g. cap=head "
                                                   "for a head of its own colour, which skin then leaves to it; "
                                                   "head+hands as skin does). Default by name: skin the head and "
                                                   "hands, sock the feet, shirt the torso. Repeatable.")] = None,
) -> None:
    """Learn the colour model (paper eq. 1-3) from example pixels of each class.

    From images: cut rectangles of each class out of one or more --image files. A region applies
    to every image unless it ends in @N, N being the image's position among the --image options
    counting from 0. For example

    \b
      blobcap-edge colours learn -i a.png -i b.png \\
          -r skin=300,80,20,20@0 -r shirt=290,160,40,60 -o colours.toml

    takes skin from a.png only and shirt from both. From a simulator take (--take DIR, recorded
    with `blobcap-edge record --camera sim://...`): every class's pixels from the label images.
    Both may be given; their pixels are pooled.
    """
    from edge.colour import diagnose, learn, report_lines, save_colours, take_blobs, take_samples
    from hal.errors import ConfigError

    images, regions = list(image or []), [_parse_region(r, len(image or [])) for r in region or []]
    regions += [_parse_point(p, len(images)) for p in point or []]
    if take is None and not images:
        raise typer.BadParameter("give --take DIR, or --image IMG with --region CLASS=x,y,w,h", param_hint="'--take'")
    if images and not regions:
        raise typer.BadParameter("--image needs at least one --region CLASS=x,y,w,h (or --point CLASS=x,y)",
                                 param_hint="'--region'")
    if regions and not images:
        raise typer.BadParameter("--region and --point need at least one --image IMG", param_hint="'--image'")
    blobs: dict[str, tuple[str, ...]] = {}
    for text in blob or []:
        name, sep, roles = text.partition("=")
        if not sep or not name.strip() or not roles.strip():
            raise typer.BadParameter(f"--blob {text!r} is not CLASS=BLOB (head, hands, feet, torso; head+hands)",
                                     param_hint="'--blob'")
        blobs[name.strip()] = tuple(r.strip() for r in roles.split("+"))
    samples: dict[str, list] = {}
    if take is not None:
        for cls, pixels in take_samples(take).items():
            samples.setdefault(cls, []).extend(pixels)
        from hal.take import Take

        blobs = {**take_blobs(Take(take).info.camera), **blobs}
    for cls, pixels in _region_samples(images, regions):
        samples.setdefault(cls, []).append(pixels)
    from edge.blobs import Perception

    try:
        model = learn(samples, blobs=blobs)
    except ValueError as exc:  # too few or unusable training pixels: the user's regions or take
        raise ConfigError(f"colours learn: {exc}") from None
    try:
        Perception.labels_of(model)
    except ValueError as exc:   # a blob no class makes: the tracker could not run on it
        missing = [n for n in Perception.CLASS_NAMES if n not in samples]
        hint = (": add " + " ".join(f"--region {n}=x,y,w,h" for n in missing)) if missing else ""
        raise ConfigError(f"colours learn: {exc}{hint}") from None
    for line in report_lines(diagnose(model, samples)):
        typer.echo(line, err=True)
    save_colours(model, out)
    counts = ", ".join(f"{name} {sum(len(p) for p in samples[name])} px" for name in model.names)
    typer.echo(f"colour model ({counts}) written to {out}", err=True)


def _parse_region(text: str, n_images: int) -> tuple[str, tuple[int, int, int, int], int | None]:
    """``CLASS=x,y,w,h[@N]`` -> (class, (x, y, w, h), N or None)."""
    return _parse_place(text, n_images, "--region", "x,y,w,h")


def _parse_point(text: str, n_images: int) -> tuple[str, tuple[int, int], int | None]:
    """``CLASS=x,y[@N]`` -> (class, (x, y), N or None)."""
    return _parse_place(text, n_images, "--point", "x,y")


def _parse_place(text: str, n_images: int, option: str, fields: str) -> tuple[str, tuple[int, ...], int | None]:
    """``CLASS=<fields>[@N]`` (pixels; `fields` "x,y,w,h" or "x,y") -> (class, numbers, N or None);
    typer.BadParameter naming `option` and the form."""
    form = f"{option} {text!r} is not CLASS={fields} or CLASS={fields}@N (pixels; N: the --image's position from 0)"
    cls, sep, rest = text.partition("=")
    where, at, index = rest.partition("@")
    try:
        numbers = tuple(int(v) for v in where.split(","))
        n = int(index) if at else None
    except ValueError:
        raise typer.BadParameter(form, param_hint=f"'{option}'") from None
    sizes_ok = len(numbers) == 2 or (len(numbers) == 4 and numbers[2] > 0 and numbers[3] > 0)
    if (not sep or not cls.strip() or len(numbers) != len(fields.split(",")) or not sizes_ok
            or numbers[0] < 0 or numbers[1] < 0):
        raise typer.BadParameter(form, param_hint=f"'{option}'")
    if n is not None and not 0 <= n < n_images:
        raise typer.BadParameter(f"{option} {text!r}: @{n} names no image; there are {n_images} --image "
                                 f"options, @0 to @{n_images - 1}", param_hint=f"'{option}'")
    return cls.strip(), numbers, n


def _region_samples(images: list[Path], regions: list) -> Iterator[tuple[str, np.ndarray]]:
    """(class, N×3 BGR pixels) for each region (x, y, w, h) or point (x, y) in each image it
    applies to."""
    import cv2

    from edge.colour import point_pixels, region_pixels
    from hal.errors import ConfigError

    for i, path in enumerate(images):
        # Checked first: cv2.imread only returns None, after printing a warning of its own.
        picture = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
        if picture is None:
            raise ConfigError(f"image {path}: {'cannot be read as an image' if path.is_file() else 'not found'}")
        for cls, rect, n in regions:
            if n is not None and n != i:
                continue
            if len(rect) == 2:
                try:
                    yield cls, point_pixels(picture, *rect)
                except ValueError as exc:
                    raise ConfigError(f"--point {cls}={rect[0]},{rect[1]} in image {path}: {exc}") from None
                continue
            x, y, w, h = rect
            if x + w > picture.shape[1] or y + h > picture.shape[0]:
                raise ConfigError(f"--region {cls}={x},{y},{w},{h}: outside image {path}, which is "
                                  f"{picture.shape[1]}×{picture.shape[0]} px")
            yield cls, region_pixels(picture, x, y, w, h)


# -- config -----------------------------------------------------------------------------------

calibrate_app = typer.Typer(help="Calibrate this camera: its intrinsics from views of a board.", no_args_is_help=True,
                            add_completion=False, rich_markup_mode=None)
app.add_typer(calibrate_app, name="calibrate")


@calibrate_app.command("intrinsics")
def calibrate_intrinsics(
    board: Annotated[str, typer.Option("--board", metavar="SPEC", help="The board: chessboard:9x6:0.025 (inner "
                                                                       "corners, square in m) or "
                                                                       "charuco:5x7:0.04:0.03[:DICT_4X4_50] (squares, "
                                                                       "square and marker in m).")],
    out: Annotated[Path, typer.Option("--out", "-o", metavar="FILE", help="The camera's intrinsics, as a one-camera "
                                                                          "rig TOML.")],
    camera: Annotated[str | None, typer.Option("--camera", "-c", metavar="URL", callback=_camera_url,
                                               help="Take the views from this camera (live, or replay:// a take or "
                                                    "video) while the board is moved in front of it.")] = None,
    images: Annotated[list[str] | None, typer.Option("--images", "-i", metavar="GLOB", help="Take the views from "
                                                     "these image files (a glob, e.g. 'calib/left*.jpg'; "
                                                     "repeat).")] = None,
    views: Annotated[int, typer.Option("--views", min=4, max=200, metavar="N", help="With --camera: stop once N "
                                                                                    "views are kept.")] = 40,
    name: Annotated[str, typer.Option("--name", help="The camera's name in the file.")] = "cam0",
    fix_aspect: Annotated[bool, typer.Option("--fix-aspect", help="Square pixels: fx = fy.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing FILE.")] = False,
) -> None:
    """Calibrate one camera's intrinsics (focal length, principal point, lens distortion).

    Hold a printed board in front of the camera and move it: near and far, tilted each way, into
    the image's corners. A view is kept when the whole board (a chessboard) or at least 6 ChArUco
    corners are found, it is sharp (not motion-blurred) and not a near copy of a kept one; each
    kept view is shown with the image coverage so far. Ctrl-C calibrates with the views kept. The
    result (RMS reprojection error, per-view errors, coverage) is printed and written as a
    one-camera rig TOML (pose at the origin).
    """
    import glob

    import cv2

    from hal.camera import open_camera
    from hal.errors import ConfigError, EndOfStream
    from hal.intrinsics import Board, Views, calibrate, intrinsics_rig

    if (camera is None) == (not images):
        raise typer.BadParameter("give the views with --camera URL or with --images GLOB (one of them)",
                                 param_hint="'--camera' / '--images'")
    if out.exists() and not force:
        raise ConfigError(f"intrinsics file {out}: exists; give --force to replace it")
    spec = Board.parse(board)
    kept: Views | None = None

    def offered(image, where: str) -> None:
        nonlocal kept
        if kept is None:
            kept = Views(spec, (image.shape[1], image.shape[0]))
        verdict = kept.offer(image)
        if verdict == "used":
            c = kept.counts
            typer.echo(f"view {len(kept.used)}{f'/{views}' if camera else ''} kept from {where} (coverage "
                       f"{kept.coverage():.0%}); so far {c['blurred']} blurred, {c['duplicate']} near copies, "
                       f"{c['no board']} without the board", err=True)

    stop = threading.Event()
    with stop_on_signals(stop, signal.SIGINT, signal.SIGTERM) as caught:
        if camera is not None:
            with open_camera(camera) as cam:
                frame = 0
                while not stop.is_set() and (kept is None or len(kept.used) < views):
                    try:
                        image = cam.read().image
                    except EndOfStream:
                        break
                    frame += 1
                    offered(image, f"frame {frame}")
        else:
            files = sorted({f for pattern in images for f in glob.glob(pattern)})
            if not files:
                raise ConfigError(f"--images {' '.join(images)}: no such files")
            for f in files:
                if stop.is_set():
                    break
                image = cv2.imread(f)
                if image is None:
                    raise ConfigError(f"image {f}: not an image OpenCV can read")
                offered(image, Path(f).name)
    if kept is None:
        raise ConfigError("no image was read: nothing to calibrate")
    if caught:
        typer.echo(f"stopped: calibrating with the {len(kept.used)} views kept", err=True)
    result = calibrate(kept.used, kept.size, fix_aspect=fix_aspect)
    intrinsics_rig(result, name).dump(out)
    K, d = result.matrix, result.dist
    worst = int(result.per_view_px.argmax())
    typer.echo(f"{name}: fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} px; distortion "
               f"{', '.join(f'{v:.4f}' for v in d)}; RMS {result.rms_px:.3f} px over {result.views} views (worst: "
               f"view {worst + 1}, {result.per_view_px[worst]:.3f} px); coverage {result.coverage:.0%}; left out: "
               f"{kept.counts['blurred']} blurred, {kept.counts['duplicate']} near copies, {kept.counts['no board']} "
               f"without the board; written to {out}", err=True)
    if result.coverage < 0.5:
        typer.echo(f"warning: the board's corners covered {result.coverage:.0%} of the image: the distortion at "
                   f"the edges is extrapolated; move the board into the image's corners too", err=True)


config_app = typer.Typer(help="Edge config files: made from a rig calibration.", no_args_is_help=True,
                         add_completion=False, rich_markup_mode=None)
app.add_typer(config_app, name="config")


@config_app.command("from-rig")
def config_from_rig(
    rig: Annotated[Path, typer.Argument(metavar="RIG", help="The rig calibration TOML (e.g. deploy/rigs/paper-5cam.toml).")],
    host: Annotated[str, typer.Option("--host", metavar="URL", help="Where the edges send: udp://HOST:PORT of the "
                                                                    "fusion host.")],
    out: Annotated[Path, typer.Option("--out", "-o", metavar="DIR", help="Folder to write edge-NAME.toml into.")],
    key: Annotated[Path, typer.Option("--key", metavar="FILE", help="The rig key's path on the edge PCs.")]
    = Path("/etc/blobcap/rig.key"),
    camera: Annotated[list[str] | None, typer.Option(
        "--camera", "-c", metavar="NAME=URL", help="Camera NAME of the rig is at URL (repeatable); the others get "
                                                   "a placeholder URL to edit.")] = None,
    state_dir: Annotated[Path, typer.Option("--state-dir", metavar="DIR", help="Where the models go on the edge "
                                                                               "PCs, a folder per camera.")]
    = Path("/var/lib/blobcap"),
    force: Annotated[bool, typer.Option("--force", help="Replace config files already in DIR.")] = False,
) -> None:
    """Write one edge config per camera of a rig: edge-NAME.toml, NAME being the camera's name.

    Each file has the camera's id (its index in the rig), its calibrated image size, the host
    URL, the key path and model paths under the state dir, and loads with `run --config`. Copy
    edge-NAME.toml to /etc/blobcap/ on that camera's PC and start blobcap-edge@NAME there. A camera
    not given with --camera gets the placeholder v4l2:///dev/video0, marked in its file: edit it.
    Existing files are not replaced without --force (nothing is written then).
    """
    import shlex
    from pathlib import PurePosixPath

    from edge.deploy import edge_configs, parse_camera_option
    from hal.calibration import Rig
    from hal.errors import ConfigError

    urls: dict[str, str] = {}
    for text in camera or []:
        name, url = parse_camera_option(text)
        if name in urls:
            raise ConfigError(f"--camera {name}=... given twice; give each camera once")
        urls[name] = url
    # The command again, for each file's header: how to make them anew after a recalibration.
    made_by = shlex.join(["blobcap-edge", "config", "from-rig", str(rig), "--host", host, "--out", str(out),
                          "--key", str(key), *[f"--camera={c}" for c in camera or []]])
    files = edge_configs(Rig.load(rig), host=host, key=PurePosixPath(key), cameras=urls,
                         state_dir=PurePosixPath(state_dir), made_by=made_by)
    existing = [f.file_name for f in files if (out / f.file_name).exists()]
    if existing and not force:
        raise ConfigError(f"--out {out}: {', '.join(existing)} already there; give --force to replace "
                          f"{'it' if len(existing) == 1 else 'them'}")
    try:
        out.mkdir(parents=True, exist_ok=True)
        for f in files:
            # Beside the target, then renamed: a crash leaves the old file or the new one, not half.
            part = out / f".{f.file_name}.part"
            part.write_text(f.text, encoding="utf-8")
            part.replace(out / f.file_name)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write the configs there ({exc.strerror or exc})") from exc
    for f in files:
        note = "  (camera URL is a placeholder: edit it)" if f.placeholder else ""
        typer.echo(f"{out / f.file_name}: camera {f.name}{note}")
    typer.echo("copy each to /etc/blobcap/ on its camera's PC, then: systemctl enable --now blobcap-edge@NAME",
               err=True)


# -- bench ------------------------------------------------------------------------------------


@app.command()
def bench(
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    frames: Annotated[int | None, typer.Option("--frames", "-n", min=1, metavar="N",
                                               help="Frames per size [default: the benchmark's own].")] = None,
    usb: Annotated[bool, typer.Option("--usb", help="Time the usb:// drivers instead: the PS3 Eye at 320×240 "
                                                    "and USB3 Vision at 1280×1024 Mono8, on their simulated "
                                                    "devices with pre-made transfers.")] = False,
) -> None:
    """Time 2DPM on simulated frames at 320×240 and 640×480: fps and milliseconds per stage.

    With --json stdout holds exactly one JSON object, {"320x240": {"2dpm_fps": ..., "stages_ms":
    {...}}, "640x480": {...}}; logs go to stderr. --usb times the USB camera drivers' cost per
    frame (reassembly, conversion, hand-over) instead.
    """
    import json

    if usb:
        from hal.camera import ps3eye, u3v

        n = frames or 200
        eye, vision = ps3eye.bench(n), u3v.bench(n)
        result = {"ps3eye_320x240": eye, "u3v_1280x1024_mono8": vision}
        if as_json:
            typer.echo(json.dumps(result, sort_keys=True))
            return
        typer.echo(f"PS3 Eye 320×240 YUYV ({n} frames): driver {eye['core_ms']:.3f} ms/frame ({eye['core_fps']:.0f} "
                   f"fps), through pyusb and the simulated device {eye['pyusb_ms']:.3f} ms ({eye['pyusb_fps']:.0f} fps); "
                   f"the camera's 187 fps leaves {1e3 / 187:.2f} ms a frame ({eye['pyusb_share_of_187fps_period']:.0%} "
                   f"used)")
        typer.echo(f"USB3 Vision 1280×1024 Mono8 ({n} frames): read {vision['read_ms_median']:.3f} ms/frame, of which "
                   f"the simulated device {vision['device_ms_median']:.3f} ms: driver {vision['driver_ms_median']:.3f} ms "
                   f"({1e3 / vision['driver_ms_median']:.0f} fps); incomplete blocks {vision['incomplete']}")
        return
    from edge import bench as edge_bench

    result = edge_bench.run() if frames is None else edge_bench.run(frames=frames)
    typer.echo(json.dumps(result, sort_keys=True) if as_json else edge_bench.format_table(result))


def main() -> None:
    run_app(app, "blobcap-edge")


if __name__ == "__main__":
    main()
