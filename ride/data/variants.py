"""Stress variants of a TUM-layout sequence: fewer frames, another aspect, another resolution.

``write_variant(src, out, every=K, aspect="16:9", scale=s)`` reads ``src`` with
``ride.data.sequence.Sequence`` and writes a new sequence with ``SequenceWriter`` (no TUM parsing
of its own): RGB, depth, ``camera.json`` and the ground-truth poses of the kept frames, consistent
with one another. The world frame is unchanged, so the source's map serves the variant.

Operations, in this order:

1. ``every=K``: keep frames 0, K, 2K, … of the source (its timestamps, so the variant runs K×
   faster along the route).
2. ``aspect="W:H"`` (or a float W / H) with ``fit``:

   - ``fit="crop"`` (default): the largest centred window of that aspect. A target **wider** than
     the source keeps the full width and crops rows (H' = round(W / a)); a narrower one keeps the
     full height and crops columns (W' = round(H · a)). The window starts at
     x0 = (W − W') // 2, y0 = (H − H') // 2 and pixels are copied, so fx, fy stay and
     cx' = cx − x0, cy' = cy − y0 (pixel centres at integers: ``ride.geometry``).
   - ``fit="pad"``: the smallest centred canvas of that aspect around the whole image; a wider
     target adds columns (W' = round(H · a)), a narrower one rows; the border is black RGB and
     depth 0 (invalid); cx' = cx + x0, cy' = cy + y0 with x0, y0 the left / top border.

3. ``scale=s`` (0 < s ≤ 1): W' = round(W s), H' = round(H s); K by
   ``ride.geometry.scale_intrinsics`` with the exact ratios sx = W'/W, sy = H'/H
   (u' = sx (u + 0.5) − 0.5). RGB is resized with area averaging; depth is sampled at the
   **nearest** source pixel to each target pixel centre (no averaging across depth edges), so a
   variant's depth values are source depth values, each at most half a source pixel from the
   exact corresponding point.

Depth keeps the source's ``depth_scale``, so the 16-bit values are copied exactly. A
``variant.json`` in ``out`` records the source, the parameters, the window and both cameras;
``write_variant`` skips the work when that record already matches (the ``runs/stress/`` cache of
``benchmarks/stress.py``).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ride.data.sequence import Camera, Sequence, SequenceWriter
from ride.errors import InvalidInputError
from ride.geometry import scale_intrinsics

VARIANT_FILE = "variant.json"
VARIANT_VERSION = 1
FITS = ("crop", "pad")


def parse_aspect(aspect: str | float) -> float:
    """'16:9' → 16 / 9; a positive number is taken as W / H."""
    if isinstance(aspect, str):
        w, sep, h = aspect.partition(":")
        try:
            a = float(w) / float(h) if sep else float(aspect)
        except (ValueError, ZeroDivisionError):
            raise InvalidInputError(f"aspect must be 'W:H' or a number, got {aspect!r}") from None
    else:
        a = float(aspect)
    if not np.isfinite(a) or a <= 0:
        raise InvalidInputError(f"aspect must be positive, got {aspect!r}")
    return a


@dataclass(frozen=True, slots=True)
class Window:
    """Where the source image sits in the variant before scaling: the variant's (before-scale)
    pixel (x, y) is the source's (x + x0, y + y0) for a crop, (x − x0, y − y0) for a pad."""

    fit: str  # "crop" | "pad" | "none"
    x0: int
    y0: int
    width: int  # variant size before scaling
    height: int


def fit_window(width: int, height: int, aspect: str | float | None, fit: str = "crop") -> Window:
    """The centred crop (or pad) window of ``aspect`` for a width × height image (module docstring)."""
    if fit not in FITS:
        raise InvalidInputError(f"fit must be one of {FITS}, got {fit!r}")
    if aspect is None:
        return Window("none", 0, 0, width, height)
    a, src = parse_aspect(aspect), width / height
    if abs(a - src) < 1e-9:
        return Window("none", 0, 0, width, height)
    wider = a > src
    if fit == "crop":
        w, h = (width, int(round(width / a))) if wider else (int(round(height * a)), height)
        return Window("crop", (width - w) // 2, (height - h) // 2, w, h)
    w, h = (int(round(height * a)), height) if wider else (width, int(round(width / a)))
    return Window("pad", (w - width) // 2, (h - height) // 2, w, h)


def variant_camera(camera: Camera, window: Window, scale: float = 1.0) -> Camera:
    """The camera of the variant: window (crop / pad) first, then the scale."""
    sign = {"crop": -1, "pad": 1, "none": 0}[window.fit]
    cx, cy = camera.cx + sign * window.x0, camera.cy + sign * window.y0
    W, H = window.width, window.height
    if scale == 1.0:
        return Camera(camera.fx, camera.fy, cx, cy, W, H, camera.depth_scale)
    W2, H2 = int(round(W * scale)), int(round(H * scale))
    K = scale_intrinsics(np.array([[camera.fx, 0, cx], [0, camera.fy, cy], [0, 0, 1.0]]), W2 / W, H2 / H)
    return Camera(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), W2, H2, camera.depth_scale)


def _apply_window(img: np.ndarray, window: Window) -> np.ndarray:
    if window.fit == "none":
        return img
    if window.fit == "crop":
        return img[window.y0 : window.y0 + window.height, window.x0 : window.x0 + window.width]
    out = np.zeros((window.height, window.width) + img.shape[2:], img.dtype)
    out[window.y0 : window.y0 + img.shape[0], window.x0 : window.x0 + img.shape[1]] = img
    return out


def nearest_source_index(n_out: int, n_in: int) -> np.ndarray:
    """For each of n_out target pixel centres, the nearest of n_in source pixels under
    u = (u' + 0.5) · n_in / n_out − 0.5 (ties to the lower index)."""
    u = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
    return np.clip(np.ceil(u - 0.5), 0, n_in - 1).astype(np.int64)


def _resize(rgb: np.ndarray, depth: np.ndarray | None, W: int, H: int):
    if rgb.shape[1] == W and rgb.shape[0] == H:
        return rgb, depth
    rgb = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)
    if depth is not None:
        rows = nearest_source_index(H, depth.shape[0])
        cols = nearest_source_index(W, depth.shape[1])
        depth = depth[rows[:, None], cols[None, :]]
    return rgb, depth


def variant_spec(every: int = 1, aspect: str | float | None = None, fit: str = "crop", scale: float = 1.0) -> dict:
    if not isinstance(every, (int, np.integer)) or isinstance(every, bool) or every < 1:
        raise InvalidInputError(f"every must be an int >= 1, got {every!r}")
    if not (0.0 < float(scale) <= 1.0):
        raise InvalidInputError(f"scale must be in (0, 1], got {scale!r}")
    if aspect is not None:
        parse_aspect(aspect)
    if fit not in FITS:
        raise InvalidInputError(f"fit must be one of {FITS}, got {fit!r}")
    return {"every": int(every), "aspect": aspect, "fit": fit, "scale": float(scale)}


def write_variant(
    src: str | Path | Sequence,
    out: str | Path,
    *,
    every: int = 1,
    aspect: str | float | None = None,  # "4:3" | "3:2" | "16:9" | W / H; None = the source's
    fit: str = "crop",  # "crop" | "pad"
    scale: float = 1.0,
    overwrite: bool = False,
) -> Path:
    """Write the variant of ``src`` to ``out`` (module docstring); returns ``out``. An ``out``
    whose ``variant.json`` records the same source and parameters is left as it is."""
    seq = src if isinstance(src, Sequence) else Sequence(src)
    spec = variant_spec(every, aspect, fit, scale)
    out = Path(out)
    record_path = out / VARIANT_FILE
    source = str(Path(seq.root).resolve())
    if record_path.is_file() and not overwrite:
        try:
            old = json.loads(record_path.read_text())
        except (OSError, json.JSONDecodeError):
            old = {}
        if old.get("version") == VARIANT_VERSION and old.get("source") == source and old.get("spec") == spec:
            return out
    if out.exists():
        shutil.rmtree(out)
    cam = seq.camera
    window = fit_window(cam.width, cam.height, aspect, fit)
    new_cam = variant_camera(cam, window, spec["scale"])
    kept = list(range(0, len(seq), spec["every"]))
    writer = SequenceWriter(out, new_cam, comment=f"variant of {source}: {json.dumps(spec)}")
    for i in kept:
        rgb = _apply_window(seq.load_rgb(i), window)
        depth = _apply_window(seq.load_depth(i), window) if seq[i].depth_path is not None else None
        rgb, depth = _resize(rgb, depth, new_cam.width, new_cam.height)
        writer.add(seq[i].timestamp, np.ascontiguousarray(rgb), depth, seq[i].T_wc)
    writer.close()
    record = {
        "version": VARIANT_VERSION,
        "source": source,
        "spec": spec,
        "window": {"fit": window.fit, "x0": window.x0, "y0": window.y0, "width": window.width, "height": window.height},
        "source_camera": cam.to_json(),
        "camera": new_cam.to_json(),
        "source_frames": kept,
        "n_frames": len(kept),
    }
    record_path.write_text(json.dumps(record, indent=2) + "\n")
    return out


def source_pixel(record: dict, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Variant pixel coordinates (u, v) → the exactly corresponding source coordinates (floats),
    from a ``variant.json`` record."""
    w, cam = record["window"], record["camera"]
    sx, sy = cam["width"] / w["width"], cam["height"] / w["height"]
    ub, vb = (np.asarray(u, float) + 0.5) / sx - 0.5, (np.asarray(v, float) + 0.5) / sy - 0.5
    sign = {"crop": 1, "pad": -1, "none": 0}[w["fit"]]
    return ub + sign * w["x0"], vb + sign * w["y0"]
