"""Stress variants of a TUM-layout sequence: fewer frames, another aspect, another camera.

``write_variant(src, out, every=K, aspect="16:9", photometry="handheld", scale=s)`` reads ``src`` with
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

3. ``photometry=Photometry(...)`` (or a preset name, ``PHOTOMETRY_PRESETS``): what another,
   worse camera does to the same light, applied to each kept frame at the source's resolution
   before the window and the scale:

   - **motion blur** over the exposure time ``exposure_s``: each pixel is averaged along its own
     motion, from its ground-truth depth and the poses of the source frame and the next one
     (the previous one for the last frame), scaled by exposure / frame interval; pixels without
     depth take the median motion of those with it;
   - **auto-exposure drift**: a gain that walks in log2 steps of ``gain_step_stops`` per source
     frame, clipped to ± ``gain_max_stops``, applied in linear light (sRGB gamma 2.2) with
     clipping, so bright regions saturate;
   - **sensor noise**: Gaussian with variance ``read_noise² + shot_noise · I`` (8-bit units);
   - **JPEG** at ``jpeg_quality`` (none when 0).

   The draws are seeded per source frame (``seed``), so a subsampled variant sees the same
   frames as the full one. Depth and poses are untouched.
4. ``scale=s`` (0 < s ≤ 1): W' = round(W s), H' = round(H s); K by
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
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ride.data.sequence import Camera, Sequence, SequenceWriter
from ride.errors import InvalidInputError
from ride.geometry import invert_pose, scale_intrinsics, unproject_depth

VARIANT_FILE = "variant.json"
VARIANT_VERSION = 1
FITS = ("crop", "pad")


@dataclass(frozen=True, slots=True)
class Photometry:
    """A worse camera's image formation (module docstring, operation 3). Zeros switch a part off."""

    exposure_s: float = 0.0  # shutter open time: motion blur along each pixel's motion
    gain_step_stops: float = 0.0  # auto-exposure drift per source frame (std of the log2 step)
    gain_max_stops: float = 1.0
    read_noise: float = 0.0  # std, 8-bit units
    shot_noise: float = 0.0  # variance per unit of 8-bit intensity
    jpeg_quality: int = 0  # 0 = no compression
    seed: int = 0

    def __post_init__(self):
        for k in ("exposure_s", "gain_step_stops", "gain_max_stops", "read_noise", "shot_noise"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise InvalidInputError(f"photometry.{k} must be a finite number >= 0, got {v!r}")
        if not (isinstance(self.jpeg_quality, int) and 0 <= self.jpeg_quality <= 100):
            raise InvalidInputError(f"photometry.jpeg_quality must be an int in [0, 100], got {self.jpeg_quality!r}")


# A hand-held or head-worn consumer camera indoors: 12 ms exposure, auto-exposure that drifts by
# about a sixth of a stop per frame, visible noise and moderate JPEG.
PHOTOMETRY_PRESETS = {
    "handheld": Photometry(
        exposure_s=0.012, gain_step_stops=0.15, gain_max_stops=1.0, read_noise=3.0, shot_noise=0.6, jpeg_quality=75
    ),
}


def parse_photometry(photometry: Photometry | str | dict | None) -> Photometry | None:
    """A ``Photometry``, a preset name, its fields as a dict, or None (the source's images)."""
    if photometry is None or isinstance(photometry, Photometry):
        return photometry
    if isinstance(photometry, str):
        if photometry not in PHOTOMETRY_PRESETS:
            raise InvalidInputError(
                f"photometry preset must be one of {sorted(PHOTOMETRY_PRESETS)}, got {photometry!r}"
            )
        return PHOTOMETRY_PRESETS[photometry]
    if isinstance(photometry, dict):
        unknown = set(photometry) - set(Photometry.__slots__)
        if unknown:
            raise InvalidInputError(
                f"photometry: unknown fields {sorted(unknown)} (known: {list(Photometry.__slots__)})"
            )
        return Photometry(**photometry)
    raise InvalidInputError(
        f"photometry must be a preset name, a dict or a Photometry, got {type(photometry).__name__}"
    )


def motion_flow(depth_m: np.ndarray, K: np.ndarray, T_wc_a: np.ndarray, T_wc_b: np.ndarray) -> np.ndarray:
    """[H, W, 2] px: where each pixel of frame a (its depth, 0 = unknown) lands in frame b, minus
    where it is. Pixels without depth, or that land behind b, take the median of the others (zero
    when none has depth)."""
    p_a = unproject_depth(K, depth_m.astype(np.float64))
    T_ba = invert_pose(T_wc_b) @ T_wc_a
    p_b = p_a @ T_ba[:3, :3].T + T_ba[:3, 3]
    H, W = depth_m.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        flow = np.stack(
            [K[0, 0] * p_b[..., 0] / p_b[..., 2] + K[0, 2] - u, K[1, 1] * p_b[..., 1] / p_b[..., 2] + K[1, 2] - v], -1
        )
    ok = (depth_m > 0) & (p_b[..., 2] > 1e-6) & np.isfinite(flow).all(-1)
    fill = np.median(flow[ok], axis=0) if ok.any() else np.zeros(2)
    flow[~ok] = fill
    return flow.astype(np.float32)


def motion_blur(rgb: np.ndarray, flow: np.ndarray, fraction: float, max_samples: int = 24) -> np.ndarray:
    """Average of ``rgb`` along ``fraction`` × each pixel's motion, centred on the pixel (a box
    shutter); samples every pixel of the longest streak, at most ``max_samples``."""
    length = float(np.abs(flow).max()) * fraction if flow.size else 0.0
    n = int(min(max_samples, np.ceil(length)))
    if n < 2:
        return rgb
    H, W = rgb.shape[:2]
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    acc = np.zeros(rgb.shape, np.float32)
    for s in np.linspace(-0.5, 0.5, n, dtype=np.float32) * np.float32(fraction):
        acc += cv2.remap(
            rgb, u + s * flow[..., 0], v + s * flow[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        )
    return np.clip(np.rint(acc / n), 0, 255).astype(np.uint8)


def exposure_gains(n: int, photometry: Photometry) -> np.ndarray:
    """log2 gain of each of n source frames: a clipped random walk from 0."""
    steps = np.random.default_rng([photometry.seed, 0]).normal(0.0, photometry.gain_step_stops, n)
    g, out = 0.0, np.zeros(n)
    for i in range(1, n):
        g = float(np.clip(g + steps[i], -photometry.gain_max_stops, photometry.gain_max_stops))
        out[i] = g
    return out


def apply_photometry(rgb: np.ndarray, gain_stops: float, photometry: Photometry, frame: int) -> np.ndarray:
    """Gain in linear light, then noise, then JPEG (the blur comes first, from ``motion_blur``)."""
    x = rgb.astype(np.float32)
    if gain_stops:
        x = 255.0 * np.clip((x / 255.0) ** 2.2 * 2.0**gain_stops, 0.0, 1.0) ** (1 / 2.2)
    if photometry.read_noise or photometry.shot_noise:
        var = photometry.read_noise**2 + photometry.shot_noise * x
        x = x + np.random.default_rng([photometry.seed, 1, frame]).normal(size=x.shape).astype(np.float32) * np.sqrt(
            var
        )
    out = np.clip(np.rint(x), 0, 255).astype(np.uint8)
    if photometry.jpeg_quality:
        ok, buf = cv2.imencode(
            ".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, photometry.jpeg_quality]
        )
        out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out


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


def variant_spec(
    every: int = 1,
    aspect: str | float | None = None,
    fit: str = "crop",
    scale: float = 1.0,
    photometry: Photometry | str | dict | None = None,
) -> dict:
    if not isinstance(every, (int, np.integer)) or isinstance(every, bool) or every < 1:
        raise InvalidInputError(f"every must be an int >= 1, got {every!r}")
    if not (0.0 < float(scale) <= 1.0):
        raise InvalidInputError(f"scale must be in (0, 1], got {scale!r}")
    if aspect is not None:
        parse_aspect(aspect)
    if fit not in FITS:
        raise InvalidInputError(f"fit must be one of {FITS}, got {fit!r}")
    spec = {"every": int(every), "aspect": aspect, "fit": fit, "scale": float(scale)}
    photo = parse_photometry(photometry)
    if photo is not None:  # absent otherwise, so records of plain variants stay as they were
        spec["photometry"] = asdict(photo)
    return spec


def write_variant(
    src: str | Path | Sequence,
    out: str | Path,
    *,
    every: int = 1,
    aspect: str | float | None = None,  # "4:3" | "3:2" | "16:9" | W / H; None = the source's
    fit: str = "crop",  # "crop" | "pad"
    scale: float = 1.0,
    photometry: Photometry | str | dict | None = None,  # a worse camera (operation 3); None = the source's
    overwrite: bool = False,
) -> Path:
    """Write the variant of ``src`` to ``out`` (module docstring); returns ``out``. An ``out``
    whose ``variant.json`` records the same source and parameters is left as it is."""
    seq = src if isinstance(src, Sequence) else Sequence(src)
    spec = variant_spec(every, aspect, fit, scale, photometry)
    photo = parse_photometry(photometry)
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
    gains = exposure_gains(len(seq), photo) if photo is not None else None
    for i in kept:
        rgb = seq.load_rgb(i)
        depth = seq.load_depth(i) if seq[i].depth_path is not None else None
        if photo is not None:
            rgb = _photometric_frame(seq, i, rgb, depth, gains[i], photo)
        rgb = _apply_window(rgb, window)
        depth = _apply_window(depth, window) if depth is not None else None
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


def _photometric_frame(
    seq: Sequence, i: int, rgb: np.ndarray, depth: np.ndarray | None, gain: float, photo: Photometry
) -> np.ndarray:
    """Frame i's blur (from its depth, ``depth``), then gain, noise and JPEG."""
    if photo.exposure_s > 0 and len(seq) > 1 and depth is not None:
        j = i + 1 if i + 1 < len(seq) else i - 1
        dt = abs(seq[j].timestamp - seq[i].timestamp)
        if dt > 0:
            flow = motion_flow(depth, seq.camera.K, seq[i].T_wc, seq[j].T_wc)
            rgb = motion_blur(rgb, flow, photo.exposure_s / dt)
    return apply_photometry(rgb, gain, photo, i)


def source_pixel(record: dict, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Variant pixel coordinates (u, v) → the exactly corresponding source coordinates (floats),
    from a ``variant.json`` record."""
    w, cam = record["window"], record["camera"]
    sx, sy = cam["width"] / w["width"], cam["height"] / w["height"]
    ub, vb = (np.asarray(u, float) + 0.5) / sx - 0.5, (np.asarray(v, float) + 0.5) / sy - 0.5
    sign = {"crop": 1, "pad": -1, "none": 0}[w["fit"]]
    return ub + sign * w["x0"], vb + sign * w["y0"]
