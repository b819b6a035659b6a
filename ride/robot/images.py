"""``sensor_msgs/Image`` and ``sensor_msgs/CompressedImage`` → RIDE arrays.

Colour frames become uint8 [H, W, 3] RGB (ARCHITECTURE.md §3): grey images are repeated over the
three channels, 16-bit ones keep their high byte, Bayer patterns are demosaiced (the pattern names
map to OpenCV's as cv_bridge maps them). Depth frames (REP 118) become float32 [H, W] metres with
0 = invalid: ``32FC1`` is metres (NaN, ±inf and ≤ 0 are invalid), ``16UC1`` / ``mono16`` is
millimetres (0 is invalid).
"""

from __future__ import annotations

import cv2
import numpy as np

from ride.errors import InvalidInputError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"

# encoding → (channels, dtype, cv2 conversion to RGB or None)
_COLOUR = {
    "rgb8": (3, np.uint8, None),
    "bgr8": (3, np.uint8, cv2.COLOR_BGR2RGB),
    "8UC3": (3, np.uint8, cv2.COLOR_BGR2RGB),  # OpenCV's own order, as cv_bridge treats it
    "rgba8": (4, np.uint8, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, np.uint8, cv2.COLOR_BGRA2RGB),
    "8UC4": (4, np.uint8, cv2.COLOR_BGRA2RGB),
    "mono8": (1, np.uint8, cv2.COLOR_GRAY2RGB),
    "8UC1": (1, np.uint8, cv2.COLOR_GRAY2RGB),
    "mono16": (1, np.uint16, cv2.COLOR_GRAY2RGB),
    "rgb16": (3, np.uint16, None),
    "bgr16": (3, np.uint16, cv2.COLOR_BGR2RGB),
    "bayer_rggb8": (1, np.uint8, cv2.COLOR_BayerBG2RGB),
    "bayer_bggr8": (1, np.uint8, cv2.COLOR_BayerRG2RGB),
    "bayer_gbrg8": (1, np.uint8, cv2.COLOR_BayerGR2RGB),
    "bayer_grbg8": (1, np.uint8, cv2.COLOR_BayerGB2RGB),
    "uyvy": (2, np.uint8, cv2.COLOR_YUV2RGB_UYVY),
    "yuv422": (2, np.uint8, cv2.COLOR_YUV2RGB_UYVY),
    "yuyv": (2, np.uint8, cv2.COLOR_YUV2RGB_YUYV),
    "yuv422_yuy2": (2, np.uint8, cv2.COLOR_YUV2RGB_YUYV),
}
DEPTH_ENCODINGS = {"32FC1": np.float32, "16UC1": np.uint16, "mono16": np.uint16}


def _raw_array(msg, channels: int, dtype) -> np.ndarray:
    """[H, W(, C)] view of an Image message's bytes, honouring ``step`` padding and endianness."""
    itemsize = np.dtype(dtype).itemsize
    row = msg.width * channels * itemsize
    data = np.asarray(msg.data, np.uint8)
    if msg.step < row or len(data) < msg.step * msg.height:
        raise InvalidInputError(
            f"Image {msg.width}×{msg.height} {msg.encoding}: step {msg.step} and {len(data)} bytes "
            f"do not hold {row} bytes per row"
        )
    rows = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<") if itemsize > 1 else np.dtype(dtype)
    a = np.ascontiguousarray(rows).view(dt).astype(dtype, copy=False)
    return a.reshape(msg.height, msg.width, channels) if channels > 1 else a.reshape(msg.height, msg.width)


def _to_rgb8(a: np.ndarray, code: int | None) -> np.ndarray:
    if a.dtype == np.uint16:
        a = (a >> 8).astype(np.uint8)
    if code is not None:
        a = cv2.cvtColor(a, code)
    return np.ascontiguousarray(a)


def decode_rgb(msg, msgtype: str) -> np.ndarray:
    """A colour/grey frame → uint8 [H, W, 3] RGB."""
    if msgtype == COMPRESSED:
        fmt = msg.format.lower()
        if "compresseddepth" in fmt:
            raise InvalidInputError(f"CompressedImage format {msg.format!r} is depth, not a colour image")
        img = cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InvalidInputError(f"CompressedImage format {msg.format!r}: cannot decode {len(msg.data)} bytes")
        channels = 1 if img.ndim == 2 else img.shape[2]
        code = {1: cv2.COLOR_GRAY2RGB, 3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}[channels]
        return _to_rgb8(img, code)
    if msgtype != IMAGE:
        raise InvalidInputError(f"{msgtype} is not an image message type ({IMAGE}, {COMPRESSED})")
    if msg.encoding not in _COLOUR:
        hint = " (a depth encoding: pass it as the depth topic)" if msg.encoding in DEPTH_ENCODINGS else ""
        raise InvalidInputError(
            f"Image encoding {msg.encoding!r} is not a supported colour encoding{hint}; supported: {', '.join(_COLOUR)}"
        )
    channels, dtype, code = _COLOUR[msg.encoding]
    return _to_rgb8(_raw_array(msg, channels, dtype), code)


def decode_depth(msg, msgtype: str) -> np.ndarray:
    """A depth frame (REP 118) → float32 [H, W] metres, 0 = invalid."""
    if msgtype != IMAGE or msg.encoding not in DEPTH_ENCODINGS:
        what = msg.encoding if msgtype == IMAGE else f"{msgtype} {getattr(msg, 'format', '')!r}"
        raise InvalidInputError(f"depth must be an {IMAGE} in {', '.join(DEPTH_ENCODINGS)}, got {what}")
    a = _raw_array(msg, 1, DEPTH_ENCODINGS[msg.encoding])
    if a.dtype == np.uint16:
        return a.astype(np.float32) * np.float32(1e-3)
    d = a.astype(np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0))


def is_depth_image(msg, msgtype: str) -> bool:
    """Whether a message of an image topic carries depth (by encoding / compressed format)."""
    if msgtype == IMAGE:
        return msg.encoding in ("32FC1", "16UC1")
    return "compresseddepth" in msg.format.lower()
