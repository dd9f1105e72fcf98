"""``aamtrack annotate``: a local web page for annotating the training frames, assisted by the model.

1. :func:`pick_frames` chooses frames that differ: farthest-point sampling over the frames
   downscaled to 32 x 24 (standardised, so lighting alone counts less) with the time as one
   more coordinate, starting from the first frame (the one ``track --init`` needs).
2. :class:`Annotation` extracts them into the output folder as ``frame_NNNNNN.png`` (NNNNNN the
   0-based frame index in the video) and keeps the points: after every change it writes
   ``frame_NNNNNN.pts`` (iBUG, 1-based: the points placed so far, in order, up to the first
   one missing) and ``annotations.json`` (every frame's points, missing ones ``null``: what a
   reload shows). ``aamtrack train DIR`` reads the folder as it is (it skips frames whose
   ``.pts`` has fewer points than the others, with a warning).
3. Once 3 frames are complete, :meth:`Annotation.propose` trains a provisional model on them
   and fits it on another frame from the shape of the nearest complete frame in time.
4. :func:`serve` answers the page on 127.0.0.1 (:class:`Handler`): the page, the frames, the
   state, and the changes. Every change needs the session's token (in the page), names a frame
   of the session and points inside its image; bodies are at most :data:`MAX_BODY` bytes.
   Requests for another host name are refused (DNS rebinding).
"""

from __future__ import annotations

import hashlib
import http.server
import json
import logging
import math
import re
import secrets
import shutil
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .landmarks import format_pts, read_landmarks
from .model import ContourSpec
from .output import atomic_output

log = logging.getLogger("aamtrack")

#: The largest request body accepted, bytes.
MAX_BODY = 64 * 1024
#: Complete frames needed before a proposal.
PROPOSAL_MIN_FRAMES = 3
#: Frames of a long video looked at when picking (evenly spread).
PICK_MAX_FRAMES = 1500
STATE_FILE = "annotations.json"
FRAME_NAME = re.compile(r"^frame_(\d{6})$")

#: The iBUG 68-point layout, for the page's point names (0-based index -> name).
IBUG68_PARTS = (("jaw", 0, 17), ("right eyebrow", 17, 22), ("left eyebrow", 22, 27), ("nose bridge", 27, 31),
                ("nostrils", 31, 36), ("right eye", 36, 42), ("left eye", 42, 48), ("outer lip", 48, 60),
                ("inner lip", 60, 68))


def point_names(n: int) -> list[str]:
    """Names of ``n`` points: the iBUG-68 parts where ``n`` is 68, else ``point k``."""
    if n == 68:
        return [f"{part} {i - a + 1}" for part, a, b in IBUG68_PARTS for i in range(a, b)]
    return [f"point {i + 1}" for i in range(n)]


def frame_name(index: int) -> str:
    return f"frame_{int(index):06d}"


# -- picking frames ----------------------------------------------------------------------------------
def thumbnails(video, max_frames: int = PICK_MAX_FRAMES, size=(32, 24)):
    """Frame indices ``(T,)`` and standardised grey thumbnails ``(T, h*w)`` of at most
    ``max_frames`` frames spread evenly over the video; also the frame count."""
    from .video import FrameSource

    src = FrameSource.open(video)
    total = src.reported_count
    step = max(1, math.ceil(total / max_frames)) if total else 1
    idx, thumbs = [], []
    for i, frame in src:
        if i % step:
            continue
        g = frame if frame.ndim == 2 else cv2.cvtColor(frame.astype(np.float32), cv2.COLOR_BGR2GRAY)
        t = cv2.resize(np.asarray(g, np.float32), size, interpolation=cv2.INTER_AREA).ravel()
        t = (t - t.mean()) / (t.std() + 1e-6)
        idx.append(i)
        thumbs.append(t)
    if not idx:
        raise InputError(f"{video}: no frames")
    return np.array(idx), np.array(thumbs), max(src.n_read, total)


def pick_frames(video, n: int = 6, time_weight: float = 3.0, appearance_cap: float = 1.0) -> list[int]:
    """``n`` frame indices (sorted) that differ in appearance and lie apart in time.

    Farthest-point sampling from frame 0: each next frame is the one whose smallest distance to
    those chosen is largest, the distance being the thumbnails' RMS difference (standardised
    grey, so a lighting change alone counts less) over its median between frames, capped at
    ``appearance_cap`` (an occluded or blurred frame differs most of all, and is the worst to
    annotate), plus ``time_weight`` times the time apart over the video's length."""
    idx, thumbs, count = thumbnails(video)
    n = min(int(n), len(idx))
    app = thumbs / np.sqrt(thumbs.shape[1])
    t = idx / max(count - 1, 1)
    sample = app[:: max(1, len(app) // 200)]
    d = np.sqrt(((sample[:, None] - sample[None]) ** 2).sum(-1))
    scale = float(np.median(d[d > 0])) if np.any(d > 0) else 1.0

    def dist(k):
        return np.minimum(np.sqrt(((app - app[k]) ** 2).sum(-1)) / scale, appearance_cap) + time_weight * np.abs(t - t[k])

    chosen = [0]
    nearest = dist(0)
    while len(chosen) < n:
        k = int(np.argmax(nearest))
        if nearest[k] <= 0:
            break
        chosen.append(k)
        nearest = np.minimum(nearest, dist(k))
    return sorted(int(idx[k]) for k in chosen)


def read_frames(video, indices) -> dict:
    """The frames ``indices`` of a video, as ``{index: frame}``."""
    from .video import FrameSource

    want = set(int(i) for i in indices)
    out = {}
    for i, frame in FrameSource.open(video):
        if i in want:
            out[i] = frame
            if len(out) == len(want):
                break
    missing = sorted(want - set(out))
    if missing:
        raise InputError(f"{video}: no frame {missing[0]} (the video has fewer frames)")
    return out


# -- the session ---------------------------------------------------------------------------------------
class Annotation:
    """The frames of one annotation folder and their points.

    ``frames``: ``{name: {"index": int, "size": (w, h), "points": [[x, y] | None] * n}}``;
    points are 0-based (x, y) pixels in memory and in ``annotations.json``, 1-based in the
    ``.pts`` files (the iBUG convention ``aamtrack train`` reads). Thread-safe: the HTTP
    server calls it from several threads."""

    def __init__(self, folder, video, n_points: int, contour: ContourSpec, template: np.ndarray | None = None):
        self.dir = Path(folder)
        self.video = Path(video)
        self.n_points = int(n_points)
        self.contour = contour
        self.template = template
        self.names = point_names(self.n_points)
        self.frames: dict = {}
        self.lock = threading.RLock()
        self._model_cache: dict = {}

    # -- files -------------------------------------------------------------------------------------
    @classmethod
    def create(cls, folder, video, n_frames: int = 6, n_points: int | None = None, contour: str | None = None,
               like=None, template=None) -> "Annotation":
        """A new folder, or an existing one taken up again (its frames and points kept).

        ``n_points`` / ``like`` (a model file: its point count and contour) / ``template`` (a
        ``.pts``: its point count, and its shape as the first frame's start) say how many
        points a frame has; an existing folder's state says it too."""
        folder = Path(folder)
        state = folder / STATE_FILE
        if state.exists():
            ann = cls.load(folder, video)
            if n_points and int(n_points) != ann.n_points:
                raise InputError(f"{folder}: its frames have {ann.n_points} points, not {n_points}; annotate into "
                                 "another folder, or leave --points out to go on with this one")
            return ann
        tmpl = None
        if like is not None:
            from .modelfile import load_model

            m = load_model(like)
            n_points = n_points or m.n_points
            contour = contour or str(m.contour)
        if template is not None:
            tmpl = read_landmarks(template)
            n_points = n_points or len(tmpl)
        if not n_points:
            raise InputError("say how many points a frame has: --points N, --like MODEL.npz or --template FILE.pts")
        if tmpl is not None and len(tmpl) != n_points:
            raise InputError(f"{template}: {len(tmpl)} points, but {n_points} were asked for")
        spec = ContourSpec.parse(contour, int(n_points))
        folder.mkdir(parents=True, exist_ok=True)
        ann = cls(folder, video, int(n_points), spec, tmpl)
        ann._extract(pick_frames(video, n_frames))  # one pass over the video for all of them
        ann.save_state()
        return ann

    @classmethod
    def load(cls, folder, video=None) -> "Annotation":
        folder = Path(folder)
        try:
            st = json.loads((folder / STATE_FILE).read_text())
            spec = ContourSpec.parse(st["contour"], int(st["n_points"]))
            ann = cls(folder, video or st["video"], int(st["n_points"]), spec,
                      None if st.get("template") is None else np.asarray(st["template"], float))
            for name, f in st["frames"].items():
                if not FRAME_NAME.match(name) or not (folder / f"{name}.png").is_file():
                    continue
                ann.frames[name] = {"index": int(f["index"]), "size": tuple(f["size"]),
                                    "points": [None if p is None else [float(p[0]), float(p[1])] for p in f["points"]]}
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise InputError(f"{folder / STATE_FILE}: not an annotation state this version reads ({e})") from None
        return ann

    def _extract(self, indices) -> list[str]:
        """Write frames ``indices`` of the video as ``frame_NNNNNN.png`` (read in one pass) and
        add them, empty; returns their names."""
        from .render import write_image

        names = []
        for index, frame in sorted(read_frames(self.video, indices).items()):
            name = frame_name(index)
            write_image(self.dir / f"{name}.png", np.clip(frame, 0, 255).astype(np.uint8))
            self.frames[name] = {"index": int(index), "size": (int(frame.shape[1]), int(frame.shape[0])),
                                 "points": [None] * self.n_points}
            names.append(name)
        return names

    def save_state(self) -> None:
        with self.lock:
            st = {"version": 1, "video": str(self.video), "n_points": self.n_points, "contour": str(self.contour),
                  "template": None if self.template is None else np.asarray(self.template).tolist(),
                  "frames": self.frames}
            with atomic_output(self.dir / STATE_FILE) as tmp:
                Path(tmp).write_text(json.dumps(st, indent=1))

    def _write_pts(self, name: str) -> None:
        pts = []
        for p in self.frames[name]["points"]:
            if p is None:
                break
            pts.append(p)
        path = self.dir / f"{name}.pts"
        if not pts:
            path.unlink(missing_ok=True)
            return
        with atomic_output(path) as tmp:
            Path(tmp).write_text(format_pts(np.array(pts)))

    # -- state --------------------------------------------------------------------------------------
    def state_of(self, name: str) -> str:
        pts = self.frames[name]["points"]
        k = sum(p is not None for p in pts)
        return "empty" if k == 0 else "complete" if k == len(pts) else "partial"

    def summary(self) -> dict:
        with self.lock:
            frames = [{"name": n, "index": f["index"], "size": f["size"], "points": f["points"], "state": self.state_of(n)}
                      for n, f in sorted(self.frames.items(), key=lambda kv: kv[1]["index"])]
            return {"video": str(self.video), "n_points": self.n_points, "names": self.names,
                    "contour": {"indices": list(self.contour.indices), "closed": self.contour.closed},
                    "template": None if self.template is None else np.asarray(self.template).tolist(),
                    "frames": frames, "proposal_min_frames": PROPOSAL_MIN_FRAMES,
                    "complete": sum(self.state_of(n) == "complete" for n in self.frames)}

    def check_name(self, name: str) -> str:
        if not isinstance(name, str) or not FRAME_NAME.match(name) or name not in self.frames:
            raise InputError(f"no frame {name!r} in this annotation")
        return name

    def _check_point(self, name: str, p) -> list | None:
        if p is None:
            return None
        if not (isinstance(p, (list, tuple)) and len(p) == 2):
            raise InputError("a point is [x, y] or null")
        x, y = p
        if isinstance(x, bool) or isinstance(y, bool) or not all(isinstance(v, (int, float)) for v in (x, y)):
            raise InputError(f"point coordinates must be numbers, got {str(p)[:80]}")
        try:
            x, y = float(x), float(y)
        except OverflowError:  # an integer of hundreds of digits
            raise InputError("point coordinates must be finite") from None
        w, h = self.frames[name]["size"]
        if not (math.isfinite(x) and math.isfinite(y)):
            raise InputError("point coordinates must be finite")
        if not (-0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5):
            raise InputError(f"point ({x:.1f}, {y:.1f}) is off the {w} x {h} frame")
        return [round(x, 3), round(y, 3)]

    def set_point(self, name: str, index, point) -> dict:
        """Place, move (``point = [x, y]``) or delete (``None``) point ``index`` of a frame; saved at once."""
        with self.lock:
            name = self.check_name(name)
            if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < self.n_points:
                raise InputError(f"point index {str(index)[:40]!r} out of range (0 .. {self.n_points - 1})")
            self.frames[name]["points"][index] = self._check_point(name, point)
            self._save(name)
            return self.frame(name)

    def set_points(self, name: str, points) -> dict:
        """Replace every point of a frame (undo, redo, a proposal); saved at once."""
        with self.lock:
            name = self.check_name(name)
            if not isinstance(points, list) or len(points) != self.n_points:
                raise InputError(f"points must be a list of {self.n_points} [x, y] or null")
            checked = [self._check_point(name, p) for p in points]
            self.frames[name]["points"] = checked
            self._save(name)
            return self.frame(name)

    def _save(self, name):
        self._write_pts(name)
        self.save_state()

    def frame(self, name: str) -> dict:
        f = self.frames[name]
        return {"name": name, "index": f["index"], "size": f["size"], "points": f["points"], "state": self.state_of(name)}

    def add_frame(self, index) -> dict:
        with self.lock:
            if isinstance(index, bool) or not isinstance(index, int) or index < 0:
                raise InputError(f"frame index {index!r} must be a whole number >= 0")
            name = frame_name(index)
            if name not in self.frames:
                self._extract([index])
                self.save_state()
            return self.frame(name)

    def drop_frame(self, name: str) -> None:
        """Move a frame's files into ``DROPPED/`` (kept, but out of training)."""
        with self.lock:
            name = self.check_name(name)
            dropped = self.dir / "dropped"
            dropped.mkdir(exist_ok=True)
            for suffix in (".png", ".pts"):
                p = self.dir / f"{name}{suffix}"
                if p.exists():
                    shutil.move(str(p), str(dropped / p.name))
            del self.frames[name]
            self.save_state()

    # -- proposals ----------------------------------------------------------------------------------
    def complete_frames(self) -> list[str]:
        return sorted((n for n in self.frames if self.state_of(n) == "complete"), key=lambda n: self.frames[n]["index"])

    def _image(self, name):
        from .video import read_image

        return read_image(self.dir / f"{name}.png")

    def provisional_model(self):
        """A model of the complete frames (cached while they stay the same)."""
        from .training import TrainingOptions, train

        done = self.complete_frames()
        if len(done) < PROPOSAL_MIN_FRAMES:
            raise InputError(f"{len(done)} complete frames; a proposal needs {PROPOSAL_MIN_FRAMES}")
        key = hashlib.sha256(json.dumps([(n, self.frames[n]["points"]) for n in done]).encode()).hexdigest()
        if key not in self._model_cache:
            self._model_cache.clear()
            images = [self._image(n) for n in done]
            pts = [np.array(self.frames[n]["points"], float) for n in done]
            # a quick model: fewer regression samples, one level (a few seconds on 2 cores)
            opt = TrainingOptions(n_perturbations=600, n_levels=1)
            self._model_cache[key] = train(images, pts, opt, contour=self.contour, names=done)
        return self._model_cache[key]

    def propose(self, name: str) -> dict:
        """The provisional model's fit on frame ``name``, from the shape of the nearest complete
        frame in time (where that fit fails the fit check, the global search's fit if it fits
        better: ``how`` is ``"nearest"`` or ``"search"``): ``points``, ``start`` (that frame),
        ``moved_px`` (RMS distance from the start to the fit) and ``moved_fraction`` (the same
        over the object's size), ``fits`` (whether it passes the check), ``seconds``."""
        from .detection import Detector, FitCheck
        from .fitting import Fitter
        from .shapes import shape_size

        t0 = time.perf_counter()
        with self.lock:
            name = self.check_name(name)
            done = [n for n in self.complete_frames() if n != name]
            if len(done) < PROPOSAL_MIN_FRAMES:
                raise InputError(f"{len(done)} other complete frames; a proposal needs {PROPOSAL_MIN_FRAMES}")
            model = self.provisional_model()
            here = self.frames[name]["index"]
            start_name = min(done, key=lambda n: abs(self.frames[n]["index"] - here))
            start = np.array(self.frames[start_name]["points"], float)
            image = self._image(name)
        fitter = Fitter(model)
        fit = fitter.fit_from_shape(image, start)
        how = "nearest"
        check = FitCheck(model)
        if not check.fit(fit).good:
            # the object moved too far from where the nearest frame has it: the global search
            found = Detector(fitter).detect(image)
            if found.fit.error < fit.error:
                fit, how = found.fit, "search"
        w, h = self.frames[name]["size"]
        pts = np.column_stack([np.clip(fit.shape[:, 0], -0.5, w - 0.5), np.clip(fit.shape[:, 1], -0.5, h - 0.5)])
        moved = float(np.sqrt(np.mean(np.sum((pts - start) ** 2, axis=1))))
        return {"name": name, "points": np.round(pts, 3).tolist(), "start": start_name, "moved_px": moved,
                "moved_fraction": moved / max(float(shape_size(start)), 1e-9), "seconds": time.perf_counter() - t0,
                "how": how, "fits": bool(check.fit(fit).good)}


# -- the HTTP side ---------------------------------------------------------------------------------------
def frames_left_out(folder) -> list[str]:
    """The frames of an annotation folder with points placed but no ``.pts`` (its first point
    missing: a ``.pts`` holds the points from the first on), each as a line for a warning;
    ``[]`` where the folder is not an annotation or cannot be read."""
    try:
        st = json.loads((Path(folder) / STATE_FILE).read_text())
        frames = st["frames"]
        out = []
        for name in sorted(frames):
            pts = frames[name]["points"]
            k = sum(p is not None for p in pts)
            if k and not (Path(folder) / f"{name}.pts").exists():
                out.append(f"{name}: {k} of {len(pts)} points placed, but not point 1; left out (place point 1 to "
                           "train on it)")
        return out
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return []


def page_html(token: str) -> bytes:
    text = (Path(__file__).parent / "web" / "annotate.html").read_text(encoding="utf-8")
    return text.replace("{{TOKEN}}", token).encode("utf-8")


class Handler(http.server.BaseHTTPRequestHandler):
    """The page's requests. ``server.annotation`` (:class:`Annotation`), ``server.token``."""

    server_version = "aamtrack-annotate"
    protocol_version = "HTTP/1.1"

    def log_message(self, fmt, *args):  # requests go to the debug log, not the terminal
        log.debug("annotate: " + fmt, *args)

    # -- replies ------------------------------------------------------------------------------------
    def _send(self, code: int, body: bytes, ctype: str = "application/json") -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        # no other site may frame the page (clickjacking)
        self.send_header("X-Frame-Options", "DENY")
        self.send_header("Content-Security-Policy", "frame-ancestors 'none'")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, code: int, obj) -> None:
        self._send(code, json.dumps(obj).encode())

    def _error(self, code: int, message: str) -> None:
        self._json(code, {"error": message})

    def _host_ok(self) -> bool:
        host = (self.headers.get("Host") or "").strip().lower()
        port = self.server.server_address[1]
        return host in (f"127.0.0.1:{port}", f"localhost:{port}")

    def _origin_ok(self) -> bool:
        """A write's ``Origin``, where the browser sends one, is the page's own."""
        origin = self.headers.get("Origin")
        port = self.server.server_address[1]
        return origin is None or origin.strip().lower() in (f"http://127.0.0.1:{port}", f"http://localhost:{port}")

    def _body(self):
        """The JSON body, or ``None`` after an error reply."""
        length = (self.headers.get("Content-Length") or "").strip()
        # ASCII digits only: str.isdigit takes '²', which int() refuses
        if not (0 < len(length) <= 12 and length.isascii() and length.isdigit()):
            self.close_connection = True
            self._error(411 if not length else 400, "a Content-Length of decimal digits is needed")
            return None
        n = int(length)
        if n > MAX_BODY:
            self.close_connection = True
            self._error(413, f"the body is {n} bytes; at most {MAX_BODY}")
            return None
        raw = self.rfile.read(n)
        try:
            return json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as e:  # ValueError: JSON, or an integer over Python's digit limit
            self._error(400, f"the body is not JSON ({str(e)[:200]})")
            return None
        except RecursionError:
            self._error(400, "the body is nested too deeply")
            return None

    # -- routes -------------------------------------------------------------------------------------
    def do_GET(self):
        if not self._host_ok():
            return self._error(403, "unknown host")
        ann: Annotation = self.server.annotation
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            return self._send(200, page_html(self.server.token), "text/html; charset=utf-8")
        if path == "/api/state":
            return self._json(200, ann.summary())
        if path == "/favicon.ico":
            return self._send(204, b"", "image/x-icon")
        m = re.match(r"^/frames/([^/]+)\.png$", path)
        if m:
            try:
                name = ann.check_name(m.group(1))
            except InputError as e:
                return self._error(404, str(e))
            return self._send(200, (ann.dir / f"{name}.png").read_bytes(), "image/png")
        return self._error(404, "no such page")

    def do_POST(self):
        self._change()

    def do_PUT(self):
        self._change()

    def _change(self):
        if not self._host_ok():
            return self._error(403, "unknown host")
        if not secrets.compare_digest(self.headers.get("X-Annotate-Token", ""), self.server.token):
            return self._error(403, "a change needs the page's token")
        if not self._origin_ok():
            return self._error(403, "a change must come from the page itself")
        body = self._body()
        if body is None:
            return None
        if not isinstance(body, dict):
            return self._error(400, "the body must be a JSON object")
        ann: Annotation = self.server.annotation
        path = self.path.split("?", 1)[0]
        try:
            m = re.match(r"^/api/frames/([^/]+)/(point|points|propose|drop)$", path)
            if m:
                name, what = m.groups()
                if what == "point":
                    return self._json(200, ann.set_point(name, body.get("index"), body.get("point")))
                if what == "points":
                    return self._json(200, ann.set_points(name, body.get("points")))
                if what == "propose":
                    return self._json(200, ann.propose(name))
                ann.drop_frame(name)
                return self._json(200, ann.summary())
            if path == "/api/frames":
                return self._json(200, ann.add_frame(body.get("index")))
        except InputError as e:
            return self._error(400, str(e))
        except ConnectionError:
            raise
        except Exception:  # a bug: the client still gets an answer, the log the traceback
            log.exception("annotate: %s %s failed", self.command, path)
            return self._error(500, "internal error (the server's log has the details)")
        return self._error(404, "no such action")


class Server(http.server.ThreadingHTTPServer):
    daemon_threads = True
    #: pending connections the socket holds (the standard library's 5 reset a burst of 40)
    request_queue_size = 64

    def handle_error(self, request, client_address):
        """A client that went away (a reload while a proposal was being made) is not an error;
        anything else is logged with its traceback, and the server goes on."""
        if isinstance(sys.exc_info()[1], ConnectionError):
            log.debug("annotate: %s went away", client_address)
            return
        log.exception("annotate: a request from %s failed", client_address)

    def __init__(self, annotation: Annotation, port: int = 0):
        super().__init__(("127.0.0.1", int(port)), Handler)
        self.annotation = annotation
        self.token = secrets.token_urlsafe(16)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/"


def serve(annotation: Annotation, port: int = 0, open_browser: bool = True, say=print) -> None:
    """Serve the page until Ctrl-C (everything is saved already, at every change)."""
    try:
        server = Server(annotation, port)
    except OSError as e:
        raise InputError(f"port {port} on 127.0.0.1: {e.strerror}; pass another --port, or 0 for a free one") from None
    say(f"aamtrack annotate: {server.url}  ({len(annotation.frames)} frames in {annotation.dir}; every change is "
        "saved at once; Ctrl-C stops)")
    if open_browser:
        import webbrowser

        threading.Thread(target=webbrowser.open, args=(server.url,), daemon=True).start()
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    s = annotation.summary()
    say(f"aamtrack annotate: {s['complete']} of {len(s['frames'])} frames complete in {annotation.dir}; next: "
        f"aamtrack train {annotation.dir} -o model.npz --contour {annotation.contour}")
