"""Wire bytes ↔ arrays, shared by every transport: image decoding, pose vectors, depth encodings
and the packed valid mask. Everything untrusted raises ``InvalidInputError`` naming the field;
poses are checked for rigidity here (``ride.validation``), and the frame as a whole (size
against the session, increasing timestamps) by the runtime's ``ride.runtime.pipeline.check_frame``.
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Sequence

import cv2
import numpy as np

from ride.errors import InvalidInputError
from ride.validation import MAX_IMAGE_SIDE_PX, validate_pose

UINT16_MAX_MM = 65535
MAX_FRAME_SIDE_PX = MAX_IMAGE_SIDE_PX  # an encoded image claiming more is refused before it is decoded
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers (not DHT/JPG/DAC)


def check_frame_size(width: int, height: int, name: str = "frame") -> None:
    """InvalidInputError unless 0 < width, height <= MAX_FRAME_SIDE_PX: the size an encoded image's
    header claims, read before decoding (the decoded frame then meets the runtime's checks)."""
    if not (0 < width <= MAX_FRAME_SIDE_PX and 0 < height <= MAX_FRAME_SIDE_PX):
        raise InvalidInputError(f"{name} is {width}x{height} px; each side must be 1..{MAX_FRAME_SIDE_PX}")


def image_header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's start-of-frame header, without decoding;
    None when ``data`` is neither (or the header is cut off)."""
    if data[:8] == PNG_SIGNATURE:
        if len(data) >= 24 and data[12:16] == b"IHDR":
            return struct.unpack(">II", data[16:24])
        return None
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # no length field
            i += 2
            continue
        (seg_len,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in JPEG_SOF:
            if i + 9 > len(data):
                return None
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return w, h
        if seg_len < 2:
            return None
        i += 2 + seg_len
    return None


class DepthEncoding(str, enum.Enum):
    FLOAT32_M = "FLOAT32_M"  # little-endian float32 metres, 0 = invalid
    UINT16_MM = "UINT16_MM"  # little-endian uint16 millimetres, 0 = invalid (ROS 16UC1)
    FLOAT32_M_NAN = "FLOAT32_M_NAN"  # little-endian float32 metres, NaN = invalid (ROS 32FC1, REP 118)


def decode_image(data: bytes) -> np.ndarray:
    """A JPEG or PNG file → uint8 [H, W, 3] RGB (alpha dropped, grey expanded, 16-bit rejected)."""
    if not data:
        raise InvalidInputError("image bytes are empty")
    size = image_header_size(data)
    if size is None:
        raise InvalidInputError(f"image bytes ({len(data)} B, starting {data[:8].hex()}) are not a decodable JPEG/PNG")
    check_frame_size(*size, name="encoded image")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InvalidInputError(f"image bytes ({len(data)} B, starting {data[:8].hex()}) are not a decodable JPEG/PNG")
    if img.dtype != np.uint8:
        raise InvalidInputError(f"image must have 8 bits per channel, got {img.dtype}")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    code = {3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}.get(img.shape[2])
    if code is None:
        raise InvalidInputError(f"image has {img.shape[2]} channels; 1, 3 or 4 are accepted")
    return cv2.cvtColor(img, code)


def encode_image(image: np.ndarray, fmt: str) -> bytes:
    """uint8 [H, W, 3] RGB → PNG or JPEG bytes (``fmt`` "png" | "jpeg")."""
    ext = {"png": ".png", "jpeg": ".jpg"}.get(fmt)
    if ext is None:
        raise InvalidInputError(f"image format must be 'png' or 'jpeg', got {fmt!r}")
    ok, buf = cv2.imencode(ext, cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InvalidInputError(f"image of shape {image.shape} cannot be encoded as {fmt}")
    return buf.tobytes()


def raw_rgb(data: bytes, width: int, height: int) -> np.ndarray:
    """Row-major RGB bytes of a width×height image → uint8 [H, W, 3] (a copy: wire buffers are read-only)."""
    if width <= 0 or height <= 0:
        raise InvalidInputError(f"raw image size must be positive, got {width}x{height}")
    if len(data) != width * height * 3:
        raise InvalidInputError(f"raw image is {len(data)} bytes; {width}x{height} RGB needs {width * height * 3}")
    return np.frombuffer(data, np.uint8).reshape(height, width, 3).copy()


def pose_from_values(values: Sequence[float], name: str) -> np.ndarray:
    """16 row-major doubles → a rigid [4, 4] float64 transform (``ride.validation.validate_pose``)."""
    if len(values) != 16:
        raise InvalidInputError(f"{name} must have 16 values (row-major 4x4), got {len(values)}")
    return validate_pose(np.asarray(values, np.float64).reshape(4, 4), name)


def encode_depth(depth: np.ndarray, valid: np.ndarray, encoding: DepthEncoding) -> tuple[bytes, np.ndarray]:
    """Depth [H, W] float32 m (0 where invalid) → (wire bytes, valid mask as sent [H, W] bool).
    UINT16_MM rounds to the nearest millimetre; depth that rounds to 0 or past 65.535 m becomes
    0 and invalid, so the mask always agrees with the bytes."""
    if encoding is DepthEncoding.FLOAT32_M:
        return np.ascontiguousarray(depth, "<f4").tobytes(), valid
    if encoding is DepthEncoding.FLOAT32_M_NAN:
        return np.where(valid, depth, np.float32(np.nan)).astype("<f4").tobytes(), valid
    mm = np.rint(depth.astype(np.float64) * 1000.0)
    valid = valid & (mm >= 1) & (mm <= UINT16_MAX_MM)
    return np.where(valid, mm, 0).astype("<u2").tobytes(), valid


def decode_depth(data: bytes, encoding: DepthEncoding, width: int, height: int) -> np.ndarray:
    """Inverse of ``encode_depth``: wire bytes → [H, W] float32 metres, 0 = invalid (NaN too for
    FLOAT32_M_NAN: what RIDE's own code reads is always 0 for invalid)."""
    floats = encoding in (DepthEncoding.FLOAT32_M, DepthEncoding.FLOAT32_M_NAN)
    dtype = np.dtype("<f4") if floats else np.dtype("<u2")
    if len(data) != width * height * dtype.itemsize:
        raise InvalidInputError(
            f"depth is {len(data)} bytes; {width}x{height} {encoding.value} needs {width * height * dtype.itemsize}"
        )
    arr = np.frombuffer(data, dtype).reshape(height, width)
    if encoding is DepthEncoding.FLOAT32_M_NAN:
        return np.nan_to_num(arr.astype(np.float32), nan=0.0)
    if floats:
        return arr.astype(np.float32)
    return (arr.astype(np.float32) / np.float32(1000.0)).astype(np.float32)


def pack_mask(valid: np.ndarray) -> bytes:
    """[H, W] bool → ceil(H·W/8) bytes, row-major, most significant bit first (numpy.packbits)."""
    return np.packbits(valid.reshape(-1)).tobytes()


def unpack_mask(data: bytes, width: int, height: int) -> np.ndarray:
    """Inverse of ``pack_mask``."""
    n = width * height
    if len(data) != (n + 7) // 8:
        raise InvalidInputError(f"valid mask is {len(data)} bytes; {width}x{height} needs {(n + 7) // 8}")
    return np.unpackbits(np.frombuffer(data, np.uint8), count=n).astype(bool).reshape(height, width)
