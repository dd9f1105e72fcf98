"""Real-imagery test sequences: a landmarked photograph composited over real video or a real
photograph, with real photographs as occluders, and exact ground truth.

A :class:`Scene` describes the sequence: the object (a :class:`Layer` cut from a landmarked
photograph with a soft alpha mask, and its landmarks in the layer's pixels), its motion
(:class:`Keyframes` of centre, scale and angle, plus a small smooth non-rigid deformation), the
background (one image, or video frames), occluders (layers moving along keyframes of their own),
camera shake, exposure drift, a moving shadow edge and sensor noise. :func:`render` draws it:

- every moving layer is motion-blurred by averaging sub-frame renderings over the exposure
  interval ``[t - 0.5, t + 0.5]`` (as many as the layer moves pixels in that interval, at most
  :data:`MAX_SUBFRAMES`), so blur and ground truth come from the same motion;
- the landmarks of frame ``t`` are the exact images of the layer's landmarks under the pose and
  deformation at time ``t``, shifted by the camera shake;
- ``occluded_fraction[t]`` is the share of the object's region (the landmarks' convex hull)
  covered by the occluders' alpha masks as drawn (blur included).

Everything is deterministic from the scene's ``seed``. The result is a
:class:`~aamtrack.synthetic.SyntheticSequence` with colour frames, so ``write`` gives an MJPG
video, training images with ``.pts`` files, ``init.pts`` and ``truth.csv``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from aamtrack.synthetic import SyntheticSequence

#: Most sub-frames averaged for one frame's motion blur.
MAX_SUBFRAMES = 12


@dataclass(frozen=True)
class Keyframes:
    """A trajectory through keyframes: ``times (K,)`` frame numbers (increasing) and
    ``values (K, d)``; between two keys the value moves with a smoothstep (it eases in and out,
    so a layer slows down at every key), and it stays at the first or last value outside."""

    times: tuple
    values: tuple

    def at(self, t: float) -> np.ndarray:
        times = np.asarray(self.times, dtype=np.float64)
        values = np.asarray(self.values, dtype=np.float64).reshape(len(times), -1)
        if t <= times[0]:
            return values[0].copy()
        if t >= times[-1]:
            return values[-1].copy()
        j = int(np.searchsorted(times, t, side="right")) - 1
        u = (t - times[j]) / (times[j + 1] - times[j])
        u = u * u * (3 - 2 * u)
        return values[j] + u * (values[j + 1] - values[j])


@dataclass(frozen=True)
class Layer:
    """An image to composite: ``image (h, w, 3) float32`` BGR grey levels 0-255 and ``alpha
    (h, w) float32`` in [0, 1]."""

    image: np.ndarray
    alpha: np.ndarray


def photo_layer(image: np.ndarray, shape: str = "rect", feather: float = 2.0) -> Layer:
    """A photograph as an occluder layer: ``shape`` "rect" (the whole photograph) or "disc"
    (the largest centred disc); ``feather``: the alpha edge's blur, pixels."""
    img = _bgr(image)
    h, w = img.shape[:2]
    alpha = np.zeros((h, w), np.float32)
    if shape == "rect":
        alpha[1:-1, 1:-1] = 1.0
    elif shape == "disc":
        cv2.circle(alpha, (w // 2, h // 2), min(w, h) // 2 - 2, 1.0, -1, cv2.LINE_AA)
    else:
        raise ValueError(f"shape must be 'rect' or 'disc', got {shape!r}")
    if feather > 0:
        alpha = cv2.GaussianBlur(alpha, (0, 0), feather)
    return Layer(img, alpha)


def planar_layer(image: np.ndarray, size: float, feather: float = 1.5) -> tuple[Layer, np.ndarray]:
    """A flat printed object (a poster) from a photograph: scaled so that ``sqrt(area)`` is
    ``size`` pixels, with a rectangular alpha. Its 12 landmarks ``(12, 2)`` (x, y layer pixels):
    8 on the outline, clockwise from the top-left corner (corners and edge midpoints; the contour
    ``0-7:closed``), then 4 inside, each a third of the way from a corner to the centre."""
    img = _bgr(image)
    h, w = img.shape[:2]
    s = size / float(np.sqrt(w * h))
    img = cv2.resize(img, (int(round(w * s)), int(round(h * s))), interpolation=cv2.INTER_AREA)
    h, w = img.shape[:2]
    pad = 4  # a margin of background so that the outline's edge is inside the layer
    out = np.zeros((h + 2 * pad, w + 2 * pad, 3), np.float32)
    out[pad:pad + h, pad:pad + w] = img
    alpha = np.zeros(out.shape[:2], np.float32)
    alpha[pad:pad + h, pad:pad + w] = 1.0
    if feather > 0:
        alpha = cv2.GaussianBlur(alpha, (0, 0), feather)
    x0, y0, x1, y1 = pad, pad, pad + w - 1, pad + h - 1
    xm, ym = (x0 + x1) / 2, (y0 + y1) / 2
    outline = [(x0, y0), (xm, y0), (x1, y0), (x1, ym), (x1, y1), (xm, y1), (x0, y1), (x0, ym)]
    inner = [(x0 + (xm - x0) * 2 / 3, y0 + (ym - y0) * 2 / 3), (x1 - (x1 - xm) * 2 / 3, y0 + (ym - y0) * 2 / 3),
             (x1 - (x1 - xm) * 2 / 3, y1 - (y1 - ym) * 2 / 3), (x0 + (xm - x0) * 2 / 3, y1 - (y1 - ym) * 2 / 3)]
    return Layer(out, alpha), np.array(outline + inner, dtype=np.float64)


def shadow_mask(size, position: float, depth: float, angle: float = 20.0, softness: float = 10.0) -> np.ndarray:
    """A shadow's edge across the frame: the light's factor ``(h, w) float32``, 1 on the lit side
    and ``1 - depth`` in the shadow, which lies beyond a straight edge at ``position`` (a fraction
    of the frame's width along the edge's normal, ``angle`` degrees from the x axis) with a
    logistic penumbra of ``softness`` pixels."""
    w, h = size
    a = np.deg2rad(angle)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    d = (x * np.cos(a) + y * np.sin(a) - position * w) / softness
    return (1.0 - depth / (1.0 + np.exp(-np.clip(d, -30, 30)))).astype(np.float32)


def face_layer(image: np.ndarray, points: np.ndarray, size: float, margin: float = 1.3) -> tuple[Layer, np.ndarray]:
    """Cut a landmarked face out of a photograph: scaled so that ``sqrt(bbox area)`` of
    ``points (n, 2)`` (x, y pixels) is ``size`` pixels, with a soft elliptical alpha around the
    head (the landmarks' box widened by ``margin`` and reaching up over the forehead). Returns
    the layer and the landmarks in its pixels."""
    pts = np.asarray(points, dtype=np.float64)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    s = size / float(np.sqrt(np.prod(hi - lo)))
    half = 1.5 * size
    centre = (lo + hi) / 2
    M = np.array([[s, 0, half - s * centre[0]], [0, s, half - s * centre[1]]])
    n = int(2 * half)
    img = cv2.warpAffine(_bgr(image), M, (n, n), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REFLECT)
    local = pts * s + M[:, 2]
    w, h = (hi - lo) * s
    alpha = np.zeros((n, n), np.float32)
    axes = (int(0.5 * w * margin), int(0.5 * h * margin * 1.15))
    cv2.ellipse(alpha, (int(half), int(half - 0.12 * h)), axes, 0, 0, 360, 1.0, -1, cv2.LINE_AA)
    alpha = cv2.GaussianBlur(alpha, (0, 0), 0.03 * size)
    return Layer(img, alpha), local


def _bgr(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return img[:, :, :3].astype(np.float32)


@dataclass(frozen=True)
class Occluder:
    """An occluder: ``layer``, its centre ``path`` (Keyframes of (x, y) frame pixels), its
    ``scale`` (layer pixels to frame pixels) and ``angle`` (degrees)."""

    layer: Layer
    path: Keyframes
    scale: float = 1.0
    angle: float = 0.0


@dataclass(frozen=True)
class Scene:
    """A real-imagery sequence; see the module docstring.

    size : (width, height) of the frames, pixels. n_frames : frames.
    object, points : the object's layer and its landmarks ``(n, 2)`` in the layer's pixels.
    pose : Keyframes of (centre x, centre y, scale, angle in degrees): the landmarks' centre in
        the frame, and the layer's scale and rotation about it.
    background : ``(H, W, 3)`` one image (cropped to the frame), or ``(T, H, W, 3)`` video frames
        (played forward and back when shorter than the sequence).
    occluders : the occluders, drawn in order over the object.
    deformation : amplitude of the smooth non-rigid deformation, in object sizes.
    shake : std of the camera shake (a low-pass random walk of the whole frame), pixels.
    exposure : Keyframes of (gain, offset) applied to the frame; ``None``: none (bright parts
        clip at 255 where the gain is above 1).
    shadow : Keyframes of (edge position, depth) of a shadow over the whole scene
        (:func:`shadow_mask`: the position a fraction of the frame's width); ``None``: none.
    noise : std of the sensor noise, grey levels. seed : the shake's and noise's seed.
    training_frames : the frames whose landmarks are given for training (``None``: six frames
        spread over those the occluders leave wholly visible). contour : the model's contour spec.
    """

    size: tuple
    n_frames: int
    object: Layer
    points: np.ndarray
    pose: Keyframes
    background: np.ndarray
    occluders: tuple = ()
    deformation: float = 0.015
    shake: float = 0.0
    exposure: Keyframes | None = None
    shadow: Keyframes | None = None
    noise: float = 2.0
    seed: int = 0
    training_frames: tuple | None = None
    contour: str = "0-16:open"
    name: str = field(default="scene")


def _similarity(centre_of_points, pose) -> np.ndarray:
    """The 2x3 map from layer pixels to frame pixels: rotate and scale about the landmarks'
    centre ``centre_of_points`` and put it at ``pose[:2]``."""
    cx, cy, s, deg = pose
    a = np.deg2rad(deg)
    R = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return np.hstack([R, (np.array([cx, cy]) - R @ centre_of_points)[:, None]])


class _Deformation:
    """A smooth displacement ``d(u, t)`` of layer pixels (a few travelling sines), amplitude
    ``amp`` pixels; its gradient stays far below 1, so ``u + d(u) = l`` has one solution."""

    def __init__(self, amp: float, size: float, rng: np.random.Generator):
        self.amp = amp
        self.k = 2 * np.pi / (1.5 * size) * rng.uniform(0.7, 1.3, size=(2, 2))
        self.w = 2 * np.pi / rng.uniform(40, 80, size=2)
        self.phase = rng.uniform(0, 2 * np.pi, size=2)

    def __call__(self, ux, uy, t):
        dx = self.amp * np.sin(self.k[0, 0] * ux + self.k[0, 1] * uy + self.w[0] * t + self.phase[0])
        dy = self.amp * np.sin(self.k[1, 0] * ux + self.k[1, 1] * uy + self.w[1] * t + self.phase[1])
        return dx, dy

    def solve(self, points, t, iterations: int = 30):
        """Layer pixels ``u (n, 2)`` with ``u + d(u, t) = points``: where the landmarks go."""
        u = points.copy()
        for _ in range(iterations):
            dx, dy = self(u[:, 0], u[:, 1], t)
            u = points - np.stack([dx, dy], axis=1)
        return u


def _warp_layer(layer: Layer, M: np.ndarray, size, deform=None, t: float = 0.0):
    """The layer drawn into the frame by the 2x3 map ``M`` (after the deformation): premultiplied
    colour ``(h, w, 3)`` and alpha ``(h, w)``."""
    w, h = size
    Minv = cv2.invertAffineTransform(M)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u0x = Minv[0, 0] * xx + Minv[0, 1] * yy + Minv[0, 2]
    u0y = Minv[1, 0] * xx + Minv[1, 1] * yy + Minv[1, 2]
    if deform is not None:
        # the layer pixel seen at x is u0 + d(u0) where u0 = M^-1 x (landmarks: u + d(u) = l)
        dx, dy = deform(u0x, u0y, t)
        u0x, u0y = u0x + dx.astype(np.float32), u0y + dy.astype(np.float32)
    mx, my = u0x.astype(np.float32), u0y.astype(np.float32)
    rgba = np.dstack([layer.image * layer.alpha[:, :, None], layer.alpha])
    out = cv2.remap(rgba, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out[:, :, :3], out[:, :, 3]


def _subframe_times(t: float, speed: float) -> np.ndarray:
    k = int(np.clip(np.ceil(speed), 1, MAX_SUBFRAMES))
    return t + (np.arange(k) + 0.5) / k - 0.5


def _blurred(positions_at, draw, t: float):
    """Average of ``draw(tau)`` over the exposure interval, with as many sub-frames as the layer
    moves pixels (``positions_at(tau) -> (n, 2)`` points of the layer, to measure it)."""
    speed = float(np.max(np.linalg.norm(positions_at(t + 0.5) - positions_at(t - 0.5), axis=1)))
    taus = _subframe_times(t, speed)
    col, alpha = None, None
    for tau in taus:
        c, a = draw(tau)
        col = c if col is None else col + c
        alpha = a if alpha is None else alpha + a
    return col / len(taus), alpha / len(taus)


def render(scene: Scene) -> SyntheticSequence:
    """Draw every frame of ``scene``; see the module docstring."""
    w, h = scene.size
    T = int(scene.n_frames)
    rng = np.random.default_rng(scene.seed)
    pts = np.asarray(scene.points, dtype=np.float64)
    size = float(np.sqrt(np.prod(pts.max(axis=0) - pts.min(axis=0))))
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
    deform = _Deformation(scene.deformation * size, size, rng) if scene.deformation > 0 else None
    # camera shake: white noise low-passed over ~3 frames, then scaled to the asked std
    shake = np.zeros((T, 2))
    if scene.shake > 0:
        raw = cv2.GaussianBlur(rng.normal(size=(T, 2)), (1, 0), 1.5, borderType=cv2.BORDER_REFLECT)
        shake = raw / max(float(raw.std()), 1e-9) * scene.shake
    bg = np.asarray(scene.background)
    frames = np.empty((T, h, w, 3), np.uint8)
    landmarks = np.empty((T, len(pts), 2))
    occ = np.zeros(T)

    def object_points(tau):
        M = _similarity(centre, scene.pose.at(tau))
        u = deform.solve(pts, tau) if deform is not None else pts
        return u @ M[:, :2].T + M[:, 2]

    def draw_object(tau):
        return _warp_layer(scene.object, _similarity(centre, scene.pose.at(tau)), (w, h), deform, tau)

    for t in range(T):
        frame = _background_frame(bg, t, w, h)
        col, a = _blurred(object_points, draw_object, t)
        frame = frame * (1 - a[:, :, None]) + col
        truth = object_points(float(t))
        hull = np.zeros((h, w), np.float32)
        cv2.fillConvexPoly(hull, cv2.convexHull(np.round(truth * 4).astype(np.int32)), 1.0, cv2.LINE_8, 2)
        covered = np.zeros((h, w), np.float32)
        for o in scene.occluders:
            ocentre = np.array(o.layer.alpha.shape[::-1], dtype=np.float64) / 2
            corners = np.array([[0, 0], [o.layer.alpha.shape[1], o.layer.alpha.shape[0]]], dtype=np.float64)

            def opoints(tau, o=o, ocentre=ocentre, corners=corners):
                M = _similarity(ocentre, (*o.path.at(tau), o.scale, o.angle))
                return corners @ M[:, :2].T + M[:, 2]

            def odraw(tau, o=o, ocentre=ocentre):
                return _warp_layer(o.layer, _similarity(ocentre, (*o.path.at(tau), o.scale, o.angle)), (w, h))

            ocol, oa = _blurred(opoints, odraw, t)
            frame = frame * (1 - oa[:, :, None]) + ocol
            covered = 1 - (1 - covered) * (1 - oa)
        occ[t] = float(np.sum(covered * hull) / max(np.sum(hull), 1.0))
        if scene.shadow is not None:  # cast on the whole scene, occluders included
            position, depth = scene.shadow.at(t)
            frame = frame * shadow_mask((w, h), position, depth)[:, :, None]
        if scene.shake > 0:
            S = np.array([[1, 0, shake[t, 0]], [0, 1, shake[t, 1]]])
            frame = cv2.warpAffine(frame.astype(np.float32), S, (w, h), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REFLECT)
            truth = truth + shake[t]
        if scene.exposure is not None:
            gain, offset = scene.exposure.at(t)
            frame = frame * gain + offset
        frame = frame + rng.normal(0, scene.noise, size=frame.shape)
        frames[t] = np.clip(np.round(frame), 0, 255).astype(np.uint8)
        landmarks[t] = truth
    training = scene.training_frames
    if training is None:
        clear = np.flatnonzero(occ == 0)
        if clear.size == 0:  # nothing wholly visible: the least covered frames
            clear = np.sort(np.argsort(occ, kind="stable")[:6])
        picks = np.unique(np.linspace(0, len(clear) - 1, 6).round().astype(int))
        training = tuple(int(clear[i]) for i in picks)
    return SyntheticSequence(frames, landmarks, occ, tuple(training), scene.contour)


def _background_frame(bg: np.ndarray, t: int, w: int, h: int) -> np.ndarray:
    """Frame ``t``'s background, ``(h, w, 3) float32``: the image, or video frame ``t`` played
    forward and back, resized to cover the frame and centre-cropped."""
    if bg.ndim == 4:
        n = len(bg)
        period = max(2 * n - 2, 1)
        i = t % period
        img = bg[i if i < n else period - i]
    else:
        img = bg
    img = _bgr(img)
    s = max(w / img.shape[1], h / img.shape[0])
    if abs(s - 1) > 1e-9:
        img = cv2.resize(img, (int(np.ceil(img.shape[1] * s)), int(np.ceil(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
    y0, x0 = (img.shape[0] - h) // 2, (img.shape[1] - w) // 2
    return img[y0:y0 + h, x0:x0 + w].astype(np.float32)
