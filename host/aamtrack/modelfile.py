"""Model files: ``np.savez`` arrays plus a JSON header, read with ``allow_pickle=False``.

The header (array ``header``, a JSON string) holds ``format_version``, the package version, the
training options, the number of points, the contour spec, the shape weight and training stats.
A file of another format version, a truncated file, missing arrays, wrong shapes or a pickled
object each give a :class:`~aamtrack.errors.ModelFormatError` naming what is wrong; nothing in
the file is ever executed.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from .errors import ModelFormatError
from .mesh import TextureTable
from .model import AppearanceModel, ContourSpec
from .output import atomic_output

#: Version 2 adds the pyramid's coarser levels (arrays ``level<l>_<name>``, headers in
#: ``levels``); version 1 files (one level) still load.
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)

_ARRAYS = ("mean_shape", "shape_modes", "shape_variances", "triangles", "pixel_triangle", "pixel_vertices",
           "pixel_weights", "pixel_xy", "mean_texture", "texture_modes", "texture_variances", "combined_modes",
           "combined_variances", "update_pose", "update_appearance")


def save_model(model: AppearanceModel, path, force: bool = True) -> None:
    """Write ``model`` to ``path`` (``.npz``) through a temporary file and a rename."""
    from . import __version__

    p = Path(path)  # checked, like every output, by atomic_output
    header = {"format_version": FORMAT_VERSION, "package": "aamtrack", "package_version": __version__,
              **_level_header(model), "levels": [_level_header(m) for m in model.levels[1:]]}
    arrays = _level_arrays(model, "")
    for level, m in enumerate(model.levels[1:], 1):
        arrays.update(_level_arrays(m, f"level{level}_"))
    with atomic_output(p, force=force) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, header=np.array(json.dumps(header)), **arrays)


def _level_header(model: AppearanceModel) -> dict:
    return {"n_points": model.n_points, "n_pixels": model.n_pixels, "n_modes": model.n_modes, "contour": str(model.contour),
            "shape_weight": model.shape_weight, "texture_image_size": list(model.texture_table.image_size),
            "options": model.options, "stats": model.stats}


def _level_arrays(model: AppearanceModel, prefix: str) -> dict:
    t = model.texture_table
    arrays = dict(
        mean_shape=model.mean_shape, shape_modes=model.shape_modes, shape_variances=model.shape_variances,
        triangles=t.triangles, pixel_triangle=t.pixel_triangle, pixel_vertices=t.pixel_vertices,
        pixel_weights=t.pixel_weights, pixel_xy=t.pixel_xy, mean_texture=model.mean_texture,
        texture_modes=model.texture_modes, texture_variances=model.texture_variances,
        combined_modes=model.combined_modes, combined_variances=model.combined_variances,
        update_pose=model.update_pose, update_appearance=model.update_appearance,
    )
    return {prefix + k: v for k, v in arrays.items()}


def load_model(path) -> AppearanceModel:
    """Load a model file written by :func:`save_model`."""
    p = Path(path)
    if not p.exists():
        raise ModelFormatError(f"{p}: no such model file")
    if p.is_dir():
        raise ModelFormatError(f"{p}: is a directory, not a model file")
    try:
        with open(p, "rb") as f:
            magic = f.read(6)
    except OSError as e:
        raise ModelFormatError(f"{p}: unreadable ({e})") from None
    # np.load takes anything that is neither a zip nor a .npy for a pickle: say what it is
    if magic[:1] == b"\x80":
        raise ModelFormatError(f"{p}: contains a pickled object; refused (model files hold plain arrays only)")
    if not (magic.startswith(b"PK") or magic.startswith(b"\x93NUMPY")):
        raise ModelFormatError(f"{p}: not an aamtrack model (an .npz file written by aamtrack train)")
    if magic.startswith(b"PK"):
        _check_member_sizes(p)
    try:
        loaded = np.load(p, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise ModelFormatError(f"{p}: a single .npy array, not an aamtrack model (.npz)")
        with loaded as z:
            names = set(z.files)
            if "header" not in names:
                raise ModelFormatError(f"{p}: not an aamtrack model (no header array)")
            try:
                header = json.loads(str(z["header"][()]))
            except (ValueError, TypeError) as e:
                raise ModelFormatError(f"{p}: the header is not valid JSON ({e})") from None
            if not isinstance(header, dict) or header.get("package") != "aamtrack":
                raise ModelFormatError(f"{p}: not an aamtrack model file")
            version = header.get("format_version")
            if version not in READABLE_VERSIONS:
                raise ModelFormatError(f"{p}: model format version {version!r}, this aamtrack reads versions "
                                       f"{', '.join(map(str, READABLE_VERSIONS))}; retrain the model")
            level_headers = header.get("levels", []) if version >= 2 else []
            if not isinstance(level_headers, list) or not all(isinstance(h, dict) for h in level_headers):
                raise ModelFormatError(f"{p}: the header's levels are not a list of level headers")
            prefixes = [""] + [f"level{level}_" for level in range(1, len(level_headers) + 1)]
            missing = [pre + a for pre in prefixes for a in _ARRAYS if pre + a not in names]
            if missing:
                raise ModelFormatError(f"{p}: missing array(s) {', '.join(missing)}")
            levels = [({a: z[pre + a] for a in _ARRAYS}, h) for pre, h in zip(prefixes, [header] + level_headers)]
    except ModelFormatError:
        raise
    except ValueError as e:
        if "pickle" in str(e).lower():
            raise ModelFormatError(f"{p}: contains a pickled object; refused (model files hold plain arrays only)") from None
        raise ModelFormatError(f"{p}: unreadable model file ({e})") from None
    except (zipfile.BadZipFile, EOFError, OSError, KeyError) as e:
        raise ModelFormatError(f"{p}: truncated or not a model file ({type(e).__name__}: {e})") from None
    model = None
    for level, (arr, h) in reversed(list(enumerate(levels))):
        m = _level_model(arr, h, p, "" if level == 0 else f"level {level}: ")
        if model is not None and model.n_points != m.n_points:
            raise ModelFormatError(f"{p}: level {level + 1} has {model.n_points} points, level {level} {m.n_points}")
        m.coarser = model
        model = m
    return model


def _check_member_sizes(p: Path) -> None:
    """Before any array is read: every member's ``.npy`` header, its declared bytes no more than
    the member holds (a header may claim terabytes in a few bytes), and all of them together
    within the memory available."""
    from .checks import check_memory
    from .errors import InputError

    total = 0
    try:
        with zipfile.ZipFile(p) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with zf.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)
                    shape, _, dtype = read_header(f, max_header_size=10000)
                    offset = f.tell()
                declared = int(np.prod(shape, dtype=object)) * dtype.itemsize
                if declared > info.file_size - offset:
                    raise ModelFormatError(f"{p}: array {info.filename[:-4]} declares {declared} bytes but holds "
                                           f"{max(info.file_size - offset, 0)}: a damaged or hostile file")
                total += declared
        check_memory(total, f"loading the model {p}")
    except InputError as e:
        raise ModelFormatError(str(e)) from None
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise ModelFormatError(f"{p}: truncated or not a model file ({type(e).__name__}: {e})") from None


def _positive(header: dict, key: str, p: Path, where: str) -> float:
    v = header[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
        raise ModelFormatError(f"{p}: {where}header value {key} is {v!r}, expected a positive number")
    return float(v)


def _level_model(arr: dict, header: dict, p: Path, where: str) -> AppearanceModel:
    """One pyramid level from its arrays and header, every shape and index checked."""
    for a, v in arr.items():
        if v.dtype == object or not (np.issubdtype(v.dtype, np.number)):
            raise ModelFormatError(f"{p}: {where}array {a} has dtype {v.dtype}, expected numbers")
        if np.issubdtype(v.dtype, np.floating) and not np.all(np.isfinite(v)):
            raise ModelFormatError(f"{p}: {where}array {a} has non-finite values")
    try:
        n = int(header["n_points"])
        ms = arr["mean_shape"]
        m = arr["mean_texture"].shape[0] if arr["mean_texture"].ndim == 1 else -1
        ks = arr["shape_modes"].shape[1] if arr["shape_modes"].ndim == 2 else -1
        kg = arr["texture_modes"].shape[1] if arr["texture_modes"].ndim == 2 else -1
        k = arr["combined_modes"].shape[1] if arr["combined_modes"].ndim == 2 else -1
        T = arr["triangles"].shape[0]
        expect = {
            "mean_shape": (n, 2), "shape_modes": (2 * n, ks), "shape_variances": (ks,), "triangles": (T, 3),
            "pixel_triangle": (m,), "pixel_vertices": (m, 3), "pixel_weights": (m, 3), "pixel_xy": (m, 2),
            "mean_texture": (m,), "texture_modes": (m, kg), "texture_variances": (kg,), "combined_modes": (ks + kg, k),
            "combined_variances": (k,), "update_pose": (4, m), "update_appearance": (k, m),
        }
        for a, shp in expect.items():
            if arr[a].shape != shp or min(shp) < 1:
                raise ModelFormatError(f"{p}: {where}array {a} has shape {arr[a].shape}, expected {shp}")
        for a in ("triangles", "pixel_vertices"):
            if arr[a].min() < 0 or arr[a].max() >= n:
                raise ModelFormatError(f"{p}: {where}array {a} indexes points outside 0..{n - 1}")
        if arr["pixel_triangle"].min() < 0 or arr["pixel_triangle"].max() >= T:
            raise ModelFormatError(f"{p}: {where}array pixel_triangle indexes triangles outside 0..{T - 1}")
        if header.get("n_pixels", m) != m:
            raise ModelFormatError(f"{p}: {where}header says {header['n_pixels']!r} texture pixels, the arrays {m}")
        contour = ContourSpec.parse(header.get("contour"), n)
        size = header["texture_image_size"]
        if (not isinstance(size, list) or len(size) != 2 or not all(isinstance(v, int) and not isinstance(v, bool)
                                                                     for v in size)
                or min(size) < 1 or arr["pixel_xy"].min() < 0 or np.any(arr["pixel_xy"].max(axis=0) >= size)):
            raise ModelFormatError(f"{p}: {where}header value texture_image_size is {size!r}, expected the "
                                   "reference frame's [width, height] holding every texture pixel")
        size = tuple(size)
        shape_weight = _positive(header, "shape_weight", p, where)
        stats, options = header.get("stats", {}), header.get("options", {})
        if not isinstance(stats, dict) or not isinstance(options, dict):
            raise ModelFormatError(f"{p}: {where}header values stats and options must be tables")
        if "E_small_perturbation_median" in stats:
            _positive(stats, "E_small_perturbation_median", p, where + "stats: ")
        table = TextureTable(
            triangles=arr["triangles"].astype(np.int32), pixel_triangle=arr["pixel_triangle"].astype(np.int32),
            pixel_vertices=arr["pixel_vertices"].astype(np.int32), pixel_weights=arr["pixel_weights"].astype(np.float64),
            pixel_xy=arr["pixel_xy"].astype(np.int32), image_size=size,
        )
        return AppearanceModel(
            mean_shape=ms.astype(np.float64), shape_modes=arr["shape_modes"].astype(np.float64),
            shape_variances=arr["shape_variances"].astype(np.float64), texture_table=table,
            mean_texture=arr["mean_texture"].astype(np.float64), texture_modes=arr["texture_modes"].astype(np.float64),
            texture_variances=arr["texture_variances"].astype(np.float64), shape_weight=shape_weight,
            combined_modes=arr["combined_modes"].astype(np.float64), combined_variances=arr["combined_variances"].astype(np.float64),
            update_pose=arr["update_pose"].astype(np.float64), update_appearance=arr["update_appearance"].astype(np.float64),
            contour=contour, stats=dict(stats), options=dict(options),
        )
    except ModelFormatError:
        raise
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise ModelFormatError(f"{p}: {where}inconsistent model file ({type(e).__name__}: {e})") from None
