"""Frames in: an RGB image (raw uint8 [H, W, 3] or JPEG/PNG file bytes), a coarse pose, a timestamp.

No image codec here: raw pixels travel as they are, encoded bytes as the caller made them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ride_client._gen import ride_pb2 as pb


@dataclass(frozen=True, slots=True)
class Frame:
    """One frame of a route.

    ``image``: uint8 RGB [H, W, 3] (sent as ``RawImage``) or the bytes of a JPEG or PNG file (sent
    as ``encoded``). ``T_cw_coarse``: [4, 4] world → camera, metres. ``timestamp_ns``: capture
    time, strictly increasing within a session."""

    image: np.ndarray | bytes
    T_cw_coarse: np.ndarray
    timestamp_ns: int

    def __post_init__(self) -> None:
        T = np.asarray(self.T_cw_coarse, np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_cw_coarse must be [4, 4], got {T.shape}")
        object.__setattr__(self, "T_cw_coarse", T)
        object.__setattr__(self, "timestamp_ns", int(self.timestamp_ns))
        if isinstance(self.image, bytes | bytearray | memoryview):
            object.__setattr__(self, "image", bytes(self.image))
        else:
            img = np.asarray(self.image)
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"image must be uint8 [H, W, 3] RGB or JPEG/PNG bytes, got {img.dtype} {img.shape}")
            object.__setattr__(self, "image", img)

    @classmethod
    def of(cls, frame) -> Frame:
        """``frame`` itself, or a Frame from any object with ``image``, ``T_cw_coarse`` and
        ``timestamp_ns`` (e.g. ``ride.runtime.pipeline.QueryFrame``)."""
        if isinstance(frame, Frame):
            return frame
        return cls(frame.image, frame.T_cw_coarse, frame.timestamp_ns)

    def to_proto(self, session_id: str) -> pb.Frame:
        msg = pb.Frame(
            session_id=session_id, T_cw_coarse=self.T_cw_coarse.ravel().tolist(), timestamp_ns=self.timestamp_ns
        )
        if isinstance(self.image, bytes):
            msg.encoded = self.image
        else:
            H, W = self.image.shape[:2]
            msg.raw.CopyFrom(pb.RawImage(rgb=np.ascontiguousarray(self.image).tobytes(), width=W, height=H))
        return msg
