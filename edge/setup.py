# SPDX-License-Identifier: MIT
"""Setting a running edge up from the console: its preview, and new models without a restart.

The console (host) sends set-up requests (`hal.setupwire`) on the edge's link; `EdgeSetup`
carries them out beside the agent's loop, which only hands it frames and takes new perceptions:

* preview: while the console asks (each request holds it for `hold_s`), a JPEG of the newest
  frame is sent at `fps`, `width` px wide: the frame with the blobs marked, the foreground mask,
  or each colour class painted in its own colour (`render_preview`). Nothing is sent while
  nobody looks: images stay on the edge.
* background: `frames` frames of the running camera (every `every`-th) make a new background
  model (`edge.background`; `occupied`: with the performer in view); its warnings are replied.
* learn: a colour class is (re)trained from regions or points drawn on a preview, on that
  preview's frame at the camera's full resolution (the last `kept` previews' frames are kept;
  without a preview number, the next frame) (`learn_class`); each reply gives `edge.colour.report_lines`. A
  model that leaves a blob unmade is refused and the edge keeps the one it has.
* save: the models in use are written to the edge's model files (the old ones kept as
  ``NAME.prev.EXT``), so a restart starts with them. Until then they live only in the process.

Real-time rules: `offer` (the loop's, each frame) takes a lock for a few stores and copies a
frame only when one is wanted; everything slow (JPEG, models, the 0.1–0.5 s colour table) runs
on the set-up thread, and the loop swaps in the new `Perception` between two frames
(`take_perception`). Replies and slices go out on the agent's sender, which never blocks (UDP).
"""

from __future__ import annotations

import collections
import logging
import shutil
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.background import (BackgroundModel, build_background, build_background_occupied, capture_warnings,
                             save_background)
from edge.blobs import Perception, find_subject, resize_to
from edge.colour import ColourModel, classify, diagnose, learn, point_pixels, region_pixels, report_lines, save_colours
from hal import auth, setupwire
from hal.clock import Clock
from hal.errors import ConfigError, WireError
from hal.wire import BLOB_NAMES, Blob, Status

__all__ = ["PALETTE", "SetupConfig", "EdgeSetup", "render_preview", "learn_class", "to_frame_px", "status_of"]

logger = logging.getLogger(__name__)

# BGR, one per colour class in the model's order (then repeating): distinct on a dark ground.
PALETTE = ((0, 215, 255), (255, 140, 0), (60, 200, 60), (200, 60, 230), (40, 40, 230), (230, 230, 60),
           (160, 160, 160), (0, 128, 255))
_BLOB_BGR = {"head": (0, 255, 255), "left_hand": (255, 80, 80), "right_hand": (80, 80, 255),
             "left_foot": (255, 200, 0), "right_foot": (0, 160, 255), "torso": (80, 255, 80)}


@dataclass(frozen=True)
class SetupConfig:
    """jpeg_quality: the previews' (0..100). kept: how many of the last previews' full frames are
    kept, so a class is learned from the frame its regions were drawn on (a console that stops
    asking while the operator draws leaves at most hold_s × fps newer ones)."""

    jpeg_quality: int = 70
    kept: int = 8


def to_frame_px(box: Sequence[float], calibrated_size: tuple[int, int], frame_size: tuple[int, int]) -> list[int]:
    """Calibrated-image pixel coordinates (x, y[, w, h]) -> the camera frame's (they differ when
    the rig was calibrated at another size)."""
    sx, sy = frame_size[0] / calibrated_size[0], frame_size[1] / calibrated_size[1]
    scale = (sx, sy) * (len(box) // 2)
    return [int(round(v * s)) for v, s in zip(box, scale)]


def render_preview(image_bgr: np.ndarray, perception: Perception, colours: ColourModel, blobs: Sequence[Blob],
                   mode: str, width_px: int) -> np.ndarray:
    """The preview of one H×W×3 BGR frame: `width_px` wide, the frame's aspect. mode "frame":
    the frame, each tracked blob circled in its colour and named; "mask": the foreground 2DPM
    sees (white) over the frame dimmed, the subject's rectangle drawn; "classes": each
    foreground pixel in its colour class's PALETTE colour (grey: foreground no class takes)."""
    h, w = image_bgr.shape[:2]
    size = (int(width_px), max(1, int(round(width_px * h / w))))
    if mode == "frame":
        out = cv2.resize(image_bgr, size, interpolation=cv2.INTER_AREA)
    else:
        small = resize_to(image_bgr, perception.processing_size)
        fg, rect = find_subject(small, perception)
        if mode == "mask":
            view = (small // 3).astype(np.uint8)
            view[fg > 0] = 255
            if rect is not None:
                x, y, rw, rh = rect
                cv2.rectangle(view, (x, y), (x + rw - 1, y + rh - 1), (0, 200, 255), 1)
        elif mode == "classes":
            # The model's own table (built once per model, as 2DPM's is): class labels, not the tracker's.
            labels = colours.lut(perception.config.lut_bits).classify(small)
            view = np.zeros_like(small)
            view[fg > 0] = (90, 90, 90)
            for k in range(len(colours.classes)):
                view[(labels == k + 1) & (fg > 0)] = PALETTE[k % len(PALETTE)]
        else:
            raise ValueError(f"preview mode {mode!r}: not frame, mask or classes")
        out = cv2.resize(view, size, interpolation=cv2.INTER_NEAREST)
    cw, ch = perception.calibrated_size
    for name, b in zip(BLOB_NAMES, blobs):
        if b.status == Status.LOST:
            continue
        c = (int(round((b.x_px + 0.5) * size[0] / cw)), int(round((b.y_px + 0.5) * size[1] / ch)))
        r = max(3, int(round(2.0 * np.sqrt(max(b.sxx + b.syy, 1.0)) * size[0] / cw)))
        cv2.circle(out, c, r, _BLOB_BGR[name], 1, cv2.LINE_AA)
        cv2.putText(out, name.replace("left_", "L ").replace("right_", "R "), (c[0] + r + 2, c[1] + 4),
                    cv2.FONT_HERSHEY_PLAIN, 0.8, _BLOB_BGR[name], 1, cv2.LINE_AA)
    return out


def learn_class(image_bgr: np.ndarray, name: str, blobs: Sequence[str], regions: Sequence[Sequence[int]],
                points: Sequence[Sequence[int]], trained: Mapping[str, list[np.ndarray]], loaded: ColourModel,
                roles: Mapping[str, tuple[str, ...]], add: bool = False
                ) -> tuple[ColourModel, dict[str, list[np.ndarray]], dict[str, tuple[str, ...]], list[str]]:
    """Train class `name` (making `blobs`) on `regions` (x, y, w, h) and `points` (x, y), frame px,
    of one frame. trained: the pixels of every class trained so far in this session (their
    fits are redone together, `edge.colour.learn`); loaded: the model the edge started with,
    whose classes not trained here are kept as they were; roles: the blobs of the trained
    classes. add: add to the class's pixels rather than replace them.
    -> (the new model, the new trained pixels, the new roles, the report lines). ValueError
    (one line) when the pixels cannot make a class or the model leaves a blob unmade."""
    pixels = [region_pixels(image_bgr, *box) for box in regions] + [point_pixels(image_bgr, *p) for p in points]
    pixels = [p for p in pixels if len(p)]
    if not pixels:
        raise ValueError(f"class {name}: the regions and points hold no pixel of the frame")
    samples = {k: list(v) for k, v in trained.items()}
    samples[name] = (samples.get(name, []) if add else []) + pixels
    new_roles = {**roles, name: tuple(blobs)}
    fitted = learn(samples, blobs={k: v for k, v in new_roles.items() if k in samples})
    by_name = {c.name: c for c in fitted.classes}
    kept = [by_name.pop(c.name, c) for c in loaded.classes]      # the loaded order, trained ones replaced
    model = ColourModel(tuple(kept) + tuple(by_name.values()))
    Perception.labels_of(model)                                  # ValueError: a blob no class makes
    return model, samples, new_roles, report_lines(diagnose(model, samples))


def status_of(colours: ColourModel, background: BackgroundModel, perception: Perception, unsaved: Sequence[str],
              preview: str | None) -> dict[str, Any]:
    """The edge's set-up status, as a reply carries it: sizes, the classes (name, blobs, palette
    colour as #rrggbb), the background's frames, what is not saved yet, the preview's mode."""
    return {"calibrated": list(perception.calibrated_size), "processing": list(perception.processing_size),
            "classes": [{"name": c.name, "blobs": list(c.roles), "colour": "#%02x%02x%02x" % PALETTE[k % len(PALETTE)][::-1]}
                        for k, c in enumerate(colours.classes)],
            "background_frames": int(background.frames), "unsaved": list(unsaved), "preview": preview}


def _keep_previous(path: Path) -> None:
    if path.exists():
        shutil.copy2(path, path.with_name(f"{path.stem}.prev{path.suffix}"))


class EdgeSetup:
    """The set-up of one running edge (module docstring). send: the agent's sender's
    `send(bytes) -> bool` (it signs, with a rig key). prepare(background, colours) -> the
    Perception for this camera (`edge.agent.prepare_perception`, bound). paths: (background,
    colours) model files, written by save."""

    def __init__(self, send: Callable[[bytes], bool], camera_id: int, epoch: int, background: BackgroundModel,
                 colours: ColourModel, perception: Perception, frame_size: tuple[int, int],
                 prepare: Callable[[BackgroundModel, ColourModel], Perception], clock: Clock,
                 paths: tuple[Path | None, Path | None] = (None, None), config: SetupConfig = SetupConfig()) -> None:
        self._send, self.camera_id, self.epoch = send, int(camera_id), int(epoch)
        self.background, self.colours, self.perception = background, colours, perception
        self._loaded = colours
        self.frame_size = tuple(frame_size)
        self._prepare, self.clock, self.paths, self.config = prepare, clock, paths, config
        self._trained: dict[str, list[np.ndarray]] = {}
        self._roles: dict[str, tuple[str, ...]] = {c.name: c.roles for c in colours.classes}
        self._unsaved: list[str] = []
        self._cond = threading.Condition()
        self._requests: collections.deque[setupwire.SetupRequest] = collections.deque()
        self._newest_id = -1
        self._preview: dict[str, Any] | None = None         # mode, width, period_ns, until_ns
        self._next_preview_ns = 0
        self._number = 0
        self._frame: tuple[np.ndarray, int, tuple[Blob, ...], int] | None = None
        self._kept: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()   # preview -> frame
        self._want_frame = False
        self._waiting: list[setupwire.SetupRequest] = []     # learn requests for the next frame
        self._collect: dict[str, Any] | None = None          # a background capture under way
        self._new_perception: Perception | None = None
        self.previews_sent = self.requests = self.refused = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- the link's thread -------------------------------------------------------------------------

    def handle(self, request: setupwire.SetupRequest) -> None:
        """A request from the host (the sync thread calls it): queued for the set-up thread. One
        for another edge process, or not newer than the newest taken, is ignored."""
        if request.camera_id != self.camera_id or request.epoch != self.epoch:
            return
        with self._cond:
            if self._newest_id >= 0 and not auth.epoch_newer(request.request_id, self._newest_id):
                self.refused += 1
                return
            self._newest_id = request.request_id
            self._requests.append(request)
            self.requests += 1
            self._cond.notify_all()

    # -- the agent's loop --------------------------------------------------------------------------

    def offer(self, image: np.ndarray, t_capture_ns: int, blobs: tuple[Blob, ...], now_ns: int, seq: int = 0) -> None:
        """The loop's newest frame (full size, the camera's `seq`) and its blobs. Cheap unless a
        frame is wanted."""
        with self._cond:
            c = self._collect
            if c is not None:
                c["seen"] += 1
                if (c["seen"] - 1) % c["every"] == 0 and len(c["images"]) < c["frames"]:
                    c["images"].append(image.copy())
                    if len(c["images"]) >= c["frames"]:
                        self._cond.notify_all()
            p = self._preview
            due = p is not None and now_ns >= self._next_preview_ns and now_ns < p["until_ns"]
            if due:
                self._next_preview_ns = now_ns + p["period_ns"]
            if due or self._want_frame:
                self._frame = (image.copy(), t_capture_ns, blobs, seq)
                self._want_frame = False
                self._cond.notify_all()

    def take_perception(self) -> Perception | None:
        """A new Perception once the models changed (then None until they change again)."""
        with self._cond:
            p, self._new_perception = self._new_perception, None
            return p

    # -- the set-up thread -------------------------------------------------------------------------

    def start(self) -> "EdgeSetup":
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"set-up camera {self.camera_id}", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def __enter__(self) -> "EdgeSetup":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                while not self._stop.is_set() and not self._requests and self._frame is None and not (
                        self._collect is not None and len(self._collect["images"]) >= self._collect["frames"]):
                    self._cond.wait(0.5)
                request = self._requests.popleft() if self._requests else None
                frame = self._frame
                done = self._collect if self._collect is not None and len(
                    self._collect["images"]) >= self._collect["frames"] else None
                if done is not None:
                    self._collect = None
            if request is not None:
                self._guard(request, self._start, request)
            if done is not None:
                self._guard(done["request"], self._finish_background, done)
            if frame is not None:
                with self._cond:
                    self._frame = None
                    learning, self._waiting = self._waiting, []
                for r in learning:
                    self._guard(r, self._learn, r, frame[0])
                if self._preview is not None and self._preview["until_ns"] > self.clock.now_ns():
                    self._guard(None, self._send_preview, frame)

    def _guard(self, r: setupwire.SetupRequest | None, fn: Callable[..., None], *args: Any) -> None:
        """fn(*args); a failure is logged and replied to `r`: it must never stop the capture."""
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001
            logger.exception("camera %d: set-up failed", self.camera_id)
            if r is not None:
                self._reply(r, "failed", f"{type(exc).__name__}: {exc}")

    def _start(self, r: setupwire.SetupRequest) -> None:
        a = r.args
        if r.op == "preview":
            now = self.clock.now_ns()
            with self._cond:
                fresh = self._preview is None or self._preview["mode"] != a["mode"]
                self._preview = {"mode": a["mode"], "width": a["width"], "period_ns": round(1e9 / a["fps"]),
                                 "until_ns": now + round(a["hold_s"] * 1e9)}
                if fresh:
                    self._next_preview_ns = 0
            self._reply(r, "done", f"preview {a['mode']} at {a['fps']:g} fps for {a['hold_s']:g} s")
        elif r.op == "background":
            with self._cond:
                old = self._collect
                self._collect = {"request": r, "frames": a["frames"], "every": a["every"], "occupied": a["occupied"],
                                 "images": [], "seen": 0}
            if old is not None:
                self._reply(old["request"], "failed", f"background capture replaced by request {r.request_id}")
            self._reply(r, "working", f"capturing the background: {a['frames']} frames, every {a['every']}"
                                      f"{', performer in view' if a['occupied'] else ''}")
        elif r.op == "learn" and a["preview"] is not None:
            image = self._kept.get(a["preview"])
            if image is None:
                self._reply(r, "failed", f"class {a['class']}: preview {a['preview']} is no longer kept (the edge keeps "
                                         f"the last {self.config.kept}); draw the regions again on a newer one")
                return
            self._learn(r, image)
        elif r.op == "learn":
            with self._cond:
                self._waiting.append(r)
                self._want_frame = True
            self._reply(r, "working", f"learning class {a['class']} from the next frame")
        elif r.op == "save":
            self._save(r)

    def _finish_background(self, c: Mapping[str, Any]) -> None:
        r = c["request"]
        if c["occupied"]:
            looks = lambda image: classify(self.colours, image) > 0  # noqa: E731
            result = build_background_occupied(c["images"], camera=f"camera {self.camera_id}",
                                               looks_like_performer=looks)
            model, doubtful = result.model, result.doubtful
        else:
            model, doubtful = build_background(c["images"], camera=f"camera {self.camera_id}"), None
        perception = self._prepare(model, self.colours)
        self._apply(model, self.colours, perception, "background")
        lines = [f"background of {model.frames} frames {model.size[0]}×{model.size[1]} in use (not saved)"]
        lines += [f"warning: {w}" for w in capture_warnings(model, doubtful, occupied=c["occupied"])]
        self._reply(r, "done", "\n".join(lines))

    def _learn(self, r: setupwire.SetupRequest, image: np.ndarray) -> None:
        a = r.args
        cal = self.perception.calibrated_size
        regions = [to_frame_px(box, cal, self.frame_size) for box in a["regions"]]
        points = [to_frame_px(p, cal, self.frame_size) for p in a["points"]]
        try:
            model, trained, roles, lines = learn_class(image, a["class"], a["blobs"], regions, points, self._trained,
                                                       self._loaded, self._roles, add=bool(a.get("add", False)))
            perception = self._prepare(self.background, model)
        except (ValueError, ConfigError) as exc:
            self._reply(r, "failed", f"class {a['class']}: {exc}; the edge keeps its colour model")
            return
        self._trained, self._roles = trained, roles
        self._apply(self.background, model, perception, "colours")
        self._reply(r, "done", "\n".join(lines + [f"colour model with {', '.join(model.names)} in use (not saved)"]))

    def _apply(self, background: BackgroundModel, colours: ColourModel, perception: Perception, what: str) -> None:
        with self._cond:
            self.background, self.colours, self.perception = background, colours, perception
            self._new_perception = perception
            if what not in self._unsaved:
                self._unsaved.append(what)

    def _save(self, r: setupwire.SetupRequest) -> None:
        bg_path, colour_path = self.paths
        written = []
        try:
            if "background" in self._unsaved and bg_path is not None:
                _keep_previous(Path(bg_path))
                save_background(self.background, bg_path)
                written.append(str(bg_path))
            if "colours" in self._unsaved and colour_path is not None:
                _keep_previous(Path(colour_path))
                save_colours(self.colours, colour_path)
                written.append(str(colour_path))
        except OSError as exc:
            self._reply(r, "failed", f"saving the models: {exc}; they stay in use, unsaved")
            return
        with self._cond:
            self._unsaved = [w for w in self._unsaved if (w == "background" and bg_path is None)
                             or (w == "colours" and colour_path is None)]
        self._reply(r, "done", f"written {', '.join(written)} (the previous kept as *.prev.*)" if written
                    else "nothing to save: the models in use are the files'")

    def _send_preview(self, frame: tuple[np.ndarray, int, tuple[Blob, ...], int]) -> None:
        p = self._preview
        image, t_capture_ns, blobs, seq = frame
        view = render_preview(image, self.perception, self.colours, blobs, p["mode"], p["width"])
        ok, jpeg = cv2.imencode(".jpg", view, [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality])
        if not ok:
            return
        try:
            parts = setupwire.slices(jpeg.tobytes(), self.camera_id, self.epoch, self._number & 0xFFFFFFFF, p["mode"],
                                     (view.shape[1], view.shape[0]), t_capture_ns, seq)
        except WireError as exc:
            logger.warning("camera %d: preview not sent: %s", self.camera_id, exc)
            return
        self._kept[self._number & 0xFFFFFFFF] = image      # the set-up thread's own: offer copied it
        while len(self._kept) > self.config.kept:
            self._kept.popitem(last=False)
        self._number += 1
        for part in parts:
            self._send(setupwire.encode(part))
        self.previews_sent += 1

    def _reply(self, r: setupwire.SetupRequest, state: str, text: str) -> None:
        with self._cond:
            mode = self._preview["mode"] if self._preview is not None else None
            status = status_of(self.colours, self.background, self.perception, self._unsaved, mode)
        self._send(setupwire.encode(setupwire.SetupReply(self.camera_id, self.epoch, r.request_id, r.op, state, text,
                                                         status)))
        log = logger.warning if state == "failed" else logger.info
        log("camera %d: set-up %s: %s", self.camera_id, r.op, text.splitlines()[0] if text else state)
