"""The ``aamtrack`` command line.

Exit status: 0 on success, 2 on bad input (a one-line message naming the file and the problem),
1 on an internal failure, 130 when interrupted (the rows so far are kept, marked incomplete).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path


from . import __version__
from .errors import AamtrackError, InputError, OutputError
from .fitting import DEFAULT_MAX_ITER
from .options import COUNT, ITERATIONS, ON_OFF, SEED, Kind
from .trackers import DEFAULT_TRACKER

log = logging.getLogger("aamtrack")

EXAMPLES_TRAIN = """examples:
  aamtrack train frames/f000.png frames/f040.png frames/f080.png -o model.npz
  aamtrack train img/*.png -o face.npz --contour 0-16:open
each IMAGE's landmarks are in a file beside it with the same stem and suffix .pts (or .asf)."""

EXAMPLES_TRACK = """examples:
  aamtrack track video.avi -m model.npz --init init.pts --tracker aam -o track.csv
  aamtrack track frames/ -m model.npz --init init.pts --tracker aam -o track.csv --backend numpy
  aamtrack track video.avi -m model.npz --init init.pts --tracker aam-pf --particles 2000 --seed 1 -o track.csv
  aamtrack track video.avi -m model.npz --init auto --tracker aam-pf -o track.csv
TRACK.csv: header frame,occluded,x0,y0,...; one row per frame from 0; 0-based pixel coordinates,
empty on frames without an estimate."""

EXAMPLES_BATCH = """examples:
  aamtrack batch clips.csv -o tracks/ --tracker aam-pf
  aamtrack batch videos/*.avi -m model.npz --init-dir inits/ -o tracks/ --workers 2
  aamtrack batch clips.csv -o tracks/ --scheduler tcp://10.0.0.5:8786
clips.csv: header video,init,model[,tracker,particles,seed]; init is a .pts path or auto.
Exit status: 0 when every video is done, 2 when any failed on bad input, 1 otherwise, 130 after
Ctrl-C (the finished videos are kept; a rerun skips them)."""

EXAMPLES_ANNOTATE = """examples:
  aamtrack annotate video.mp4 -o frames/ --points 14 --contour 0-13:closed
  aamtrack annotate face.mp4 -o frames/ --points 68 --contour 0-16:open --frames 8
  aamtrack annotate video.mp4 -o frames/ --like model.npz --no-browser --port 8000
then: aamtrack train frames/ -o model.npz --contour SPEC"""

EXAMPLES_FIT = """examples:
  aamtrack fit image.png -m model.npz --init start.pts -o fitted.pts"""

EXAMPLES_DEMO = """examples:
  aamtrack demo                      # writes ./aamtrack-demo
  aamtrack demo --out /tmp/demo --quick
  aamtrack demo --paper              # also the paper's ac-aam and aam-pf, as written"""


def _arg_type(kind):
    """An argparse type from an option :class:`~aamtrack.options.Kind` (the library's own check)."""
    def parse(text):
        try:
            return kind.parse(text)
        except InputError as e:
            raise argparse.ArgumentTypeError(str(e).replace("it must be", "must be")) from None
    parse.__name__ = kind.what  # argparse names the type in its message
    return parse


def _arg_type_switch(text):
    from .options import parse_switch

    try:
        return parse_switch(text)
    except InputError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


_arg_type_switch.__name__ = "switch"


def _add_option_flags(p: argparse.ArgumentParser, sources: dict, titles: dict | None = None) -> None:
    """Add one flag per field of the option dataclasses in ``sources`` (a label, such as a
    tracker's name, to its class), with the help and defaults of the fields: a flag shared by
    several labels is added once, its default given per label where they differ. Flags are
    grouped by the labels that use them (``titles``: a group title per frozenset of labels)."""
    import dataclasses

    from .options import describe_default, flag_of

    by_flag: dict = {}
    for label, cls in sources.items():
        for f in dataclasses.fields(cls):
            by_flag.setdefault(flag_of(f), {})[label] = f
    groups: dict = {}
    for flag, users in by_flag.items():
        f = next(iter(users.values()))
        texts: dict = {}
        for label, fu in users.items():
            texts.setdefault(describe_default(fu), []).append(label)
        if len(texts) == 1:
            default = f"default {next(iter(texts))}"
        else:
            default = "default " + "; ".join(f"{t} for {', '.join(labels)}" for t, labels in texts.items())
        key = frozenset(users)
        if key not in groups:
            title = (titles or {}).get(key)
            groups[key] = p.add_argument_group(title) if title else p
        meta = f.metadata
        kw = dict(default=None, dest=_dest(flag), help=f"{meta['help']} ({default})".replace("%", "%%"))
        if meta.get("kind") is not None:
            kw["type"] = _arg_type(meta["kind"])
        elif meta["choices"] is ON_OFF:
            kw["type"] = _arg_type_switch
            kw["metavar"] = "on|off"
        else:
            choices = meta["choices"]
            kw["choices"] = choices
            if all(isinstance(c, int) for c in choices):
                kw["type"] = int
        if "metavar" not in kw and (meta.get("metavar") or "choices" not in kw):
            kw["metavar"] = meta.get("metavar") or flag.lstrip("-").upper().replace("-", "_")
        groups[key].add_argument(flag, **kw)


def _dest(flag: str) -> str:
    return "opt_" + flag.lstrip("-").replace("-", "_")


def _given_options(args, cls) -> dict:
    """The fields of options class ``cls`` whose flags were given on the command line."""
    import dataclasses

    from .options import flag_of

    out = {}
    for f in dataclasses.fields(cls):
        v = getattr(args, _dest(flag_of(f)), None)
        if v is not None:
            out[f.name] = v
    return out


_ITERATIONS = _arg_type(ITERATIONS)
_COUNT = _arg_type(COUNT)
_SEED = _arg_type(SEED)


def _add_common(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true", help="no progress bar, only errors")
    g.add_argument("-v", "--verbose", action="store_true", help="per-frame details on standard error")


def _add_backend(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=("auto", "opencl", "numpy"), default="auto",
                   help="compute backend: opencl (the kernels), numpy (the float64 reference) or auto "
                        "(opencl when an OpenCL device is found, else numpy); default auto")
    p.add_argument("--device", default=None,
                   help="OpenCL device in PYOPENCL_CTX syntax, e.g. '0' or '0:1' (platform:device); "
                        "default: $PYOPENCL_CTX, else the first device")
    p.add_argument("--kernel-variant", default=None, choices=("runs-pairs", "runs-4byte", "group"),
                   help="the score kernel's variant (default: the fastest measured on the device, see 'aamtrack devices')")
    p.add_argument("--no-autotune", action="store_true",
                   help="do not time the kernel variants: the device rule decides (reproducible runs)")


def _add_tracker_flags(p: argparse.ArgumentParser) -> None:
    """``--max-iter``, every tracker option's flag, the backend's and the common ones (track, batch)."""
    from .trackers import TRACKER_OPTIONS

    p.add_argument("--max-iter", type=_ITERATIONS, default=None,
                   help=f"AAM search iterations per frame (aam, ac-aam; aam-pf's first frame) (default {DEFAULT_MAX_ITER})")
    _add_option_flags(p, TRACKER_OPTIONS, {
        frozenset(TRACKER_OPTIONS): "particle trackers (ac, ac-aam, aam-pf); defaults derived from the model where it says so",
        frozenset({"aam-pf"}): "the AAM particle filter (aam-pf)",
        frozenset({"ac", "ac-aam"}): "active contours (ac, ac-aam)"})
    _add_backend(p)
    _add_common(p)


class _Parser(argparse.ArgumentParser):
    """Option errors as one line on standard error and exit status 2, like every bad input."""

    def error(self, message):
        self.exit(2, f"aamtrack: error: {message} (see '{self.prog} --help')\n")

    def parse_args(self, args=None, namespace=None):
        """As argparse's, but options no command takes are reported by the command's own parser:
        its help named, and the flags nearest each misspelt one suggested."""
        ns, extras = self.parse_known_args(args, namespace)
        if not extras:
            return ns
        import difflib

        sub = next((a for a in self._actions if isinstance(a, argparse._SubParsersAction)), None)
        command = sub.choices.get(getattr(ns, "command", None)) if sub is not None else None
        target = command or self
        known = [s for a in target._actions for s in a.option_strings if s.startswith("--")]
        hints = []
        for word in extras:
            if word.startswith("-"):
                close = difflib.get_close_matches(word.split("=", 1)[0], known, n=2, cutoff=0.75)
                if close:
                    hints.append(f"{word}: did you mean {' or '.join(close)}?")
        text = f"unrecognized arguments: {' '.join(extras)}" + (f" ({'; '.join(hints)})" if hints else "")
        target.error(text)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="aamtrack", description="Occlusion-robust Active Appearance Model tracking "
                                     "(Hoffmann, Herbst and Hunter, VISAPP 2007).")
    parser.add_argument("--version", action="version", version=f"aamtrack {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("train", help="train an AAM from annotated images", epilog=EXAMPLES_TRAIN,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="+", metavar="IMAGE",
                   help="annotated images (each with a .pts or .asf file of the same stem beside it), or folders: "
                        "every image in a folder that has one")
    p.add_argument("-o", "--output", required=True, metavar="MODEL.npz", help="the model file to write")
    p.add_argument("--contour", default=None, metavar="SPEC",
                   help="the outline points and whether the outline is closed, e.g. 0-13:closed or 0-16:open; default all "
                        "points, closed (68 points: the iBUG jaw, 0-16:open); a closed outline must not cross itself")
    p.add_argument("--triangles", default=None, metavar="FILE",
                   help="a given triangulation: one triangle a line, three 0-based landmark indices "
                        "(default: the Delaunay triangulation of the mean shape)")
    from .training import TrainingOptions

    _add_option_flags(p, {"train": TrainingOptions})
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    _add_common(p)

    p = sub.add_parser("track", help="track an object through a video", epilog=EXAMPLES_TRACK,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("video", metavar="VIDEO", help="a video file OpenCV can read, or a directory of frames (sorted by name)")
    p.add_argument("-m", "--model", required=True, metavar="MODEL.npz", help="the trained model (aamtrack train)")
    p.add_argument("--init", required=True, metavar="INIT.pts",
                   help="the object's landmarks on the first frame (.pts), or 'auto': find the object in the first "
                        "frame by a global search")
    p.add_argument("--tracker", default=DEFAULT_TRACKER, choices=("aam", "ac", "ac-aam", "aam-pf"),
                   help="aam: the deterministic AAM tracker; ac: the active-contour particle filter alone; "
                        "ac-aam: the contour tracker initialising the AAM, switched off under occlusion; "
                        "aam-pf: the AAM-based particle filter with occlusion detection; default aam-pf")
    p.add_argument("-o", "--output", required=True, metavar="TRACK.csv",
                   help="the track to write: a row per frame (frame, occluded, then x and y of each point)")
    p.add_argument("--paper", action="store_true",
                   help="the tracker exactly as the paper wrote it: aam-pf without the fit check, re-detection, "
                        "refinement, recovery updates, growing noise, partial-occlusion weights and hierarchical "
                        "scoring; ac-aam with the "
                        "contour's own occlusion test (flags given beside it still apply)")
    p.add_argument("--overlay", default=None, metavar="OUT.mp4", help="also write the frames with the estimate drawn (.mp4 or .avi)")
    p.add_argument("--plot", default=None, metavar="OUT.png", help="also write a plot of the track (centroid per frame, occlusion shaded)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    _add_tracker_flags(p)

    p = sub.add_parser("batch", help="track many videos on Dask (a local cluster, or --scheduler)", epilog=EXAMPLES_BATCH,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="+", metavar="MANIFEST.csv | VIDEO",
                   help="a manifest CSV (columns video, init, model; optional tracker, particles, seed; paths relative "
                        "to it), or with -m the videos themselves")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR",
                   help="folder of the outputs: <stem>.csv per video, summary.csv, report.md")
    p.add_argument("-m", "--model", default=None, metavar="MODEL.npz", help="the model of every VIDEO (the shorthand)")
    p.add_argument("--init-dir", default=None, metavar="DIR",
                   help="with -m: each VIDEO's first-frame landmarks are DIR/<stem>.pts ('auto': a global search "
                        "of each video's first frame)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a running Dask scheduler, e.g. tcp://host:8786 (default: a local cluster of worker processes)")
    p.add_argument("--workers", type=_COUNT, default=None, metavar="N",
                   help="worker processes of the local cluster (default: one per core; each gets cores / N PoCL threads)")
    p.add_argument("--tracker", default=DEFAULT_TRACKER, choices=("aam", "ac", "ac-aam", "aam-pf"),
                   help="the tracker of rows (and videos) that name none; default aam-pf")
    p.add_argument("--paper", action="store_true", help="the trackers exactly as the paper wrote them (as for track)")
    p.add_argument("--overlay", action="store_true", help="also write OUTDIR/<stem>.mp4 with the estimate drawn")
    _add_tracker_flags(p)

    p = sub.add_parser("annotate", help="annotate training frames of a video on a local web page", epilog=EXAMPLES_ANNOTATE,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("video", metavar="VIDEO", help="a video file OpenCV can read, or a directory of frames")
    p.add_argument("-o", "--output", required=True, metavar="DIR",
                   help="the folder of the frames (frame_NNNNNN.png) and their points (frame_NNNNNN.pts); "
                        "an existing one is taken up again")
    p.add_argument("--frames", type=_COUNT, default=6, metavar="N",
                   help="frames to pick, far apart in time and appearance (default 6; the page adds and drops frames)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--points", type=_arg_type(Kind(True, lambda v: v >= 3, "a whole number of at least 3")), default=None,
                   metavar="N", help="landmarks per frame")
    g.add_argument("--like", default=None, metavar="MODEL.npz", help="as many landmarks as this model has (and its contour)")
    g.add_argument("--template", default=None, metavar="FILE.pts",
                   help="as many landmarks as this file has; its shape is drawn as a guide on empty frames")
    p.add_argument("--contour", default=None, metavar="SPEC",
                   help="the outline drawn on the page, e.g. 0-13:closed or 0-16:open (default all points, closed; 68 "
                        "points: the iBUG jaw, 0-16:open)")
    p.add_argument("--port", type=_arg_type(Kind(True, lambda v: 0 <= v <= 65535, "a port number")), default=0,
                   help="the port on 127.0.0.1 (default: a free one)")
    p.add_argument("--no-browser", action="store_true", help="print the address only, do not open a browser")
    _add_common(p)

    p = sub.add_parser("fit", help="one AAM search on one image", epilog=EXAMPLES_FIT,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("image", metavar="IMAGE")
    p.add_argument("-m", "--model", required=True, metavar="MODEL.npz", help="the trained model (aamtrack train)")
    p.add_argument("--init", required=True, metavar="INIT.pts",
                   help="the starting landmarks (.pts), or 'auto': start from a global search of the image")
    p.add_argument("-o", "--output", required=True, metavar="OUT.pts", help="the fitted landmarks to write (.pts)")
    p.add_argument("--overlay", default=None, metavar="OUT.png", help="also write the image with the start and the fit drawn")
    p.add_argument("--max-iter", type=_ITERATIONS, default=DEFAULT_MAX_ITER, help=f"AAM search iterations (default {DEFAULT_MAX_ITER})")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    _add_backend(p)
    _add_common(p)

    p = sub.add_parser("devices", help="list the OpenCL platforms and devices, and which one would be used")
    p.add_argument("--device", default=None, help="the --device value to check (PYOPENCL_CTX syntax)")

    p = sub.add_parser("bench", help="the kernel benchmark at a quick size", epilog="examples:\n  aamtrack bench\n  aamtrack bench --particles 5000 --pixels 5000 --modes 15",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--particles", type=_COUNT, default=1000, help="particles scored per frame (default 1000)")
    p.add_argument("--pixels", type=_arg_type(Kind(True, lambda v: v >= 16, "a whole number of at least 16")), default=5000,
                   help="texture pixels of the synthetic model (default 5000)")
    p.add_argument("--modes", type=_COUNT, default=15, help="appearance modes of the synthetic model (default 15)")
    p.add_argument("--device", action="append", default=None, help="device(s) to time (default: every device found)")

    p = sub.add_parser("demo", help="the paper's experiment on the built-in synthetic sequence", epilog=EXAMPLES_DEMO,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="aamtrack-demo", metavar="DIR", help="output folder (default ./aamtrack-demo)")
    p.add_argument("--quick", action="store_true", help="fewer particles and iterations (for tests)")
    p.add_argument("--seed", type=_SEED, default=0, help="seed of the sequence's noise and the trackers (default 0)")
    p.add_argument("--paper", action="store_true",
                   help="also run ac-aam and aam-pf exactly as the paper wrote them (as track --paper), beside the "
                   "defaults, with rows marked --paper in the table")
    _add_backend(p)
    _add_common(p)
    return parser


def _setup_logging(args) -> None:
    level = logging.DEBUG if getattr(args, "verbose", False) else logging.ERROR if getattr(args, "quiet", False) else logging.WARNING
    logging.basicConfig(level=level, format="aamtrack: %(message)s", stream=sys.stderr)


def _show_progress(args) -> bool | None:
    return False if getattr(args, "quiet", False) else None


def _training_images(paths) -> list[tuple[Path, bool]]:
    """The images named, with every annotated image of each folder named in its place (in
    natural order), each with whether it came from a folder; a folder with no annotated image
    is an error."""
    from .landmarks import find_landmarks_for
    from .video import image_files

    out = []
    for arg in paths:
        p = Path(arg)
        if not p.is_dir():
            out.append((p, False))
            continue
        from .annotate import frames_left_out

        for line in frames_left_out(p):
            log.warning("%s: %s", p, line)
        found = []
        for f in image_files(p):
            try:
                find_landmarks_for(f)
            except InputError:
                continue
            found.append(f)
        if not found:
            raise InputError(f"{p}: the folder holds no image with a .pts or .asf landmark file of the same stem beside it")
        out.extend((f, True) for f in found)
    return out


def cmd_train(args) -> int:
    from .landmarks import find_landmarks_for, read_landmarks
    from .modelfile import save_model
    from .output import check_writable
    from .progress import Progress
    from .training import TrainingOptions, train
    from .video import read_image

    check_writable(args.output, force=args.force)
    images, lms, names, in_folder = [], [], [], []
    for path, from_folder in _training_images(args.images):
        img = read_image(path)
        lm_path = find_landmarks_for(path)
        lms.append(read_landmarks(lm_path, (img.shape[1], img.shape[0])))
        images.append(img)
        names.append(str(path))
        in_folder.append(from_folder)
    # a folder's frames with fewer points than the others are annotations still in progress
    # (aamtrack annotate writes the points placed so far): left out, with a warning
    most = max((len(p) for p in lms), default=0)
    short = [i for i, p in enumerate(lms) if in_folder[i] and len(p) < most]
    for i in short:
        log.warning("%s: %d of %d points (an annotation in progress); left out", names[i], len(lms[i]), most)
    if short:
        keep = [i for i in range(len(lms)) if i not in set(short)]
        images, lms, names = [images[i] for i in keep], [lms[i] for i in keep], [names[i] for i in keep]
    opt = TrainingOptions(**_given_options(args, TrainingOptions))
    bar = Progress("training", len(images), enabled=_show_progress(args))
    triangles = None
    if args.triangles is not None:
        from .landmarks import read_triangles
        from .mesh import check_triangles

        triangles = check_triangles(read_triangles(args.triangles), len(lms[0]) if lms else 0, name=args.triangles)
    model = train(images, lms, opt, contour=args.contour, names=names, progress=lambda d, t: bar.update(d, t),
                  triangles=triangles)
    bar.close()
    save_model(model, args.output, force=args.force)
    if not args.quiet:
        print(f"{args.output}: {model.n_points} points, {model.n_pixels} texture pixels, {model.n_modes} modes, "
              f"trained on {len(images)} images")
    return 0


def _backend(args):
    from .backends import get_backend

    return get_backend(args.backend, device=args.device, variant=args.kernel_variant,
                       autotune=False if args.no_autotune else None)


def _warn_unused_flags(args) -> None:
    """Say which of the tracker flags given do not apply to the tracker chosen (they are ignored)."""
    import dataclasses

    from .options import flag_of
    from .trackers import AAM_SEARCHING, TRACKER_OPTIONS

    mine = {flag_of(f) for f in dataclasses.fields(TRACKER_OPTIONS[args.tracker])} if args.tracker in TRACKER_OPTIONS else set()
    every = {flag_of(f) for cls in set(TRACKER_OPTIONS.values()) for f in dataclasses.fields(cls)}
    unused = sorted(f for f in every - mine if getattr(args, _dest(f)) is not None)
    if args.max_iter is not None and args.tracker not in AAM_SEARCHING:
        unused.append("--max-iter")
    if unused:
        log.warning("%s: not used by --tracker %s; ignored", ", ".join(unused), args.tracker)


def cmd_track(args) -> int:
    from .modelfile import load_model
    from .output import check_writable
    from .progress import Progress
    from .runner import TrackInterrupted, track_video
    from .trackers import TRACKER_OPTIONS

    for out in (args.output, args.overlay, args.plot):
        if out is not None:
            check_writable(out, force=args.force)
    model = load_model(args.model)
    options = _given_options(args, TRACKER_OPTIONS[args.tracker]) if args.tracker in TRACKER_OPTIONS else {}
    _warn_unused_flags(args)
    bar = Progress("tracking", None, enabled=_show_progress(args))
    try:
        run = track_video(args.video, model, args.init, args.output, args.tracker, _backend(args), options=options,
                          paper=args.paper, max_iter=args.max_iter, overlay=args.overlay, plot=args.plot,
                          force=args.force, progress=lambda done, total: bar.update(done, total))
    except TrackInterrupted as e:
        bar.close()
        where = f"the rows so far are in {e.kept}" if e.kept else "nothing was kept"
        print(f"aamtrack: interrupted after {e.rows} frames; {where}", file=sys.stderr)
        return 130
    except BaseException:
        bar.close()
        raise
    bar.close()
    if run.stopped_early:
        print(f"aamtrack: {args.video}: reading stopped after {run.frames} of {run.reported_frames} frames "
              f"(corrupt or truncated file); {args.output} has {run.frames} rows", file=sys.stderr)
    elif not args.quiet:
        print(f"{args.output}: {run.frames} frames tracked with {args.tracker}")
    return 0


def _output_folder(path, what: str) -> Path:
    """``-o DIR``: made where missing; a file there, or a folder that cannot be made, is bad input."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: not a folder (-o names the {what} folder)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{out}: cannot make the {what} folder ({e.strerror})") from None
    from .output import probe_folder

    probe_folder(out, f"{out} (the {what} folder)")
    return out


def cmd_batch(args) -> int:
    import importlib.util

    from . import batch

    if importlib.util.find_spec("distributed") is None:
        print("aamtrack: error: batch needs Dask's distributed scheduler: pip install 'aamtrack[batch]'", file=sys.stderr)
        return 2
    from .trackers import TRACKER_OPTIONS

    if args.model is not None:
        if args.init_dir is None:
            raise InputError("with -m MODEL, --init-dir DIR names the folder of the videos' <stem>.pts files (or 'auto')")
        if args.init_dir != "auto" and not Path(args.init_dir).is_dir():
            raise InputError(f"{args.init_dir}: no such folder (--init-dir)")
        jobs = batch.jobs_from_videos(args.inputs, args.model, args.init_dir, args.tracker)
    else:
        if len(args.inputs) != 1:
            raise InputError(f"{len(args.inputs)} inputs without -m MODEL: give one manifest CSV, or the videos with "
                             "-m MODEL --init-dir DIR")
        if args.init_dir is not None:
            log.warning("--init-dir: used with -m MODEL only; the manifest names each video's init")
        jobs = batch.read_manifest(args.inputs[0], args.tracker)
    out = _output_folder(args.output, "output")
    settings = batch.BatchSettings(options={t: _given_options(args, cls) for t, cls in TRACKER_OPTIONS.items()},
                                   paper=args.paper, max_iter=args.max_iter, backend=args.backend,
                                   device=args.device, overlay=args.overlay, variant=args.kernel_variant,
                                   autotune=False if args.no_autotune else None)
    if not args.verbose:  # Dask's own INFO lines (workers starting, comms) are not for the user
        import distributed  # its import sets its loggers' levels: set ours after it

        logging.getLogger(distributed.__name__).setLevel(logging.ERROR)
    say = (lambda text: None) if args.quiet else (lambda text: print(text, file=sys.stderr))
    return batch.run_batch(jobs, out, settings, scheduler=args.scheduler, workers=args.workers,
                           show_progress=_show_progress(args), say=say)


def cmd_annotate(args) -> int:
    from .annotate import Annotation, serve

    out = _output_folder(args.output, "annotation")
    ann = Annotation.create(out, args.video, args.frames, n_points=args.points, contour=args.contour, like=args.like,
                            template=args.template)
    say = (lambda text: None) if args.quiet else (lambda text: print(text, file=sys.stderr, flush=True))
    serve(ann, args.port, open_browser=not args.no_browser, say=say)
    return 0


def cmd_fit(args) -> int:
    from .fitting import Fitter
    from .landmarks import write_pts
    from .modelfile import load_model
    from .runner import find_object, read_init
    from .output import check_writable
    from .video import read_image

    for out in (args.output, args.overlay):
        if out is not None:
            check_writable(out, force=args.force)
    model = load_model(args.model)
    init = None if args.init == "auto" else read_init(args.init, model.n_points)
    frame = read_image(args.image)
    fitter = Fitter(model, _backend(args), max_iter=args.max_iter)
    if init is None:
        init = find_object(fitter.device, frame, args.image)
    res = fitter.fit_from_shape(frame, init)
    write_pts(args.output, res.shape)
    from .detection import FitCheck

    verdict = FitCheck(model).fit(res)
    if args.overlay:
        from . import render

        img = render.to_bgr(frame)
        render.draw_shape(img, init, render.YELLOW, model.contour.closed, points=False)
        render.draw_shape(img, res.shape, render.GREEN, model.contour.closed)
        render.label(img, f"start (yellow), fit (green): E {verdict.error_ratio:.2f} of the reference, "
                          f"{'passes' if verdict.good else 'fails'} the fit check")
        render.write_image(args.overlay, img, force=args.force)
    # E in words: eq. 4's sum over the texture pixels, and against what the fit check accepts
    print(f"{args.output}: E {res.error:.4g} (the squared texture residual summed over {model.n_pixels} pixels; "
          f"{verdict.error_ratio:.2f} of the training perturbations' median, so it "
          f"{'passes' if verdict.good else 'fails'} the fit check) after {res.iterations} search iterations"
          f"{'' if res.converged else ' (all of --max-iter: each still lowered E by more than the stopping tolerance)'}"
          f"; {res.n_outside} samples off the image")
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    run_demo(args.out, quick=args.quick, seed=args.seed, backend=_backend(args), quiet=args.quiet,
             show_progress=_show_progress(args), paper=args.paper)
    return 0


def cmd_devices(args) -> int:
    from .backends.opencl import device_report

    print(device_report(args.device))
    return 0


def cmd_bench(args) -> int:
    from .microbench.kernels import NUMPY_BASELINE, run

    res = run(sizes=((args.particles, args.pixels, args.modes),), devices=args.device, repeats=3,
              log=lambda s: print(s))
    rows = res["rows"]
    base = {r["method"]: r["ms"] for r in rows}
    print()
    print(f"{'method':34s} {'ms/frame':>10s} {'vs numpy':>9s} {'vs remap':>9s} {'of ceiling':>10s}")
    print(f"(numpy: {NUMPY_BASELINE}, a float32 reimplementation of the score in NumPy; remap: a cv2.remap loop)")
    for r in rows:
        extra = ""
        if r["method"].startswith("opencl"):
            ceil = res["devices"][r["method"].split()[1]]["ceiling_samples_per_s"]
            extra = f"{base[NUMPY_BASELINE] / r['ms']:8.1f}x {base['cv2.remap loop'] / r['ms']:8.1f}x {r['samples_per_s'] / ceil:9.0%}"
        print(f"{r['method']:34s} {r['ms']:10.2f} {extra}")
    return 0


def _command_line_hint(e: AamtrackError) -> str:
    """The flags that answer a library error, for the command line's message."""
    from .errors import BackendUnavailable, OutputExists

    if isinstance(e, OutputExists):
        return "; pass --force to overwrite it"
    if isinstance(e, BackendUnavailable):
        return " (on the command line: --device P:D, or --backend numpy)"
    return ""


COMMANDS = {"train": cmd_train, "track": cmd_track, "batch": cmd_batch, "annotate": cmd_annotate, "fit": cmd_fit, "demo": cmd_demo, "devices": cmd_devices, "bench": cmd_bench}


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    _setup_logging(args)
    try:
        return COMMANDS[args.command](args)
    except OutputError as e:  # not bad input, not a fault of ours: the message says what to do
        print(f"aamtrack: error: {e}", file=sys.stderr)
        return 1
    except AamtrackError as e:  # bad input, or a backend that cannot run here: say what to pass instead
        print(f"aamtrack: error: {e}{_command_line_hint(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("aamtrack: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # an internal failure: one line, the traceback only with --verbose
        if getattr(args, "verbose", False):
            raise
        print(f"aamtrack: internal error: {type(e).__name__}: {e} (rerun with --verbose for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
