"""A robot camera as ``sensor_msgs/CameraInfo`` describes it, and its undistortion.

RIDE's pipeline is pinhole (``K`` only). A camera with non-zero distortion ``D`` is rectified
before RIDE sees a frame: the undistortion maps are computed once per camera
(``cv2.initUndistortRectifyMap``, ``cv2.fisheye.initUndistortRectifyMap`` for ``equidistant``),
and every frame is remapped bilinearly (depth ground truth with nearest neighbour, so no depth
is blended across an edge). Everything downstream (refined pose, depth, anchors, the published
CameraInfo) is in the *rectified* camera: the same optical frame, intrinsics ``K_rect``, no
distortion.

``K_rect`` is the camera's own ``K`` by default (``new_K="same"``): the field of view and the
pixel grid the map is rendered at stay what the calibration says, the centre of the image is
untouched, and only a border is lost (black, outside the sensor) or cropped. ``new_K="alpha0"``
takes ``cv2.getOptimalNewCameraMatrix(alpha=0)``: every output pixel is valid, at a zoom;
``new_K="projection"`` takes CameraInfo's ``P[:3, :3]``, what ROS ``image_proc`` rectifies to.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ride.errors import InvalidInputError

# CameraInfo.distortion_model values (sensor_msgs/distortion_models.hpp) and their D lengths
DISTORTION_MODELS = {"plumb_bob": (5,), "rational_polynomial": (8, 12, 14), "equidistant": (4,)}
MAX_DISTORTION_COEF = 100.0  # |coefficient| above this is not a lens (CameraInfo.d of real cameras is < 10)
NEW_K_CHOICES = ("same", "alpha0", "projection")


@dataclass(frozen=True, slots=True, kw_only=True)
class CameraModel:
    """Intrinsics [3, 3] px and distortion of a width × height image (CameraInfo K, D, P)."""

    K: np.ndarray  # [3, 3]
    D: np.ndarray  # [n] distortion coefficients, in distortion_model's order
    distortion_model: str
    width: int
    height: int
    P: np.ndarray | None = None  # [3, 4] projection after rectification (CameraInfo P), or None
    frame_id: str = ""

    def __post_init__(self) -> None:
        K = np.asarray(self.K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise InvalidInputError(f"camera K must be a finite [3, 3], got shape {K.shape}")
        if not (K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1 and K[1, 0] == 0 and K[2, 0] == 0 and K[2, 1] == 0):
            raise InvalidInputError(f"camera K is not an upper-triangular pinhole matrix: {K.round(3).tolist()}")
        if abs(K[0, 1]) > 1e-9:
            raise InvalidInputError(f"camera K has skew {K[0, 1]:.4g}: RIDE's pinhole model has none")
        if self.width <= 0 or self.height <= 0:
            raise InvalidInputError(f"camera size must be positive, got {self.width}×{self.height}")
        D = np.asarray(self.D, np.float64).reshape(-1)
        if not np.all(np.isfinite(D)):
            raise InvalidInputError(f"camera D has non-finite values: {D[:16].tolist()}")
        if np.any(np.abs(D) > MAX_DISTORTION_COEF):
            raise InvalidInputError(f"camera D has coefficients beyond ±{MAX_DISTORTION_COEF:g}: {D[:16].tolist()}")
        if np.any(D != 0):
            if self.distortion_model not in DISTORTION_MODELS:
                raise InvalidInputError(
                    f"distortion_model {self.distortion_model!r} is not supported "
                    f"(supported: {', '.join(DISTORTION_MODELS)})"
                )
            if len(D) not in DISTORTION_MODELS[self.distortion_model]:
                raise InvalidInputError(
                    f"{self.distortion_model} needs {' or '.join(map(str, DISTORTION_MODELS[self.distortion_model]))} "
                    f"distortion coefficients, CameraInfo.d has {len(D)}"
                )
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "D", D)

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.D != 0))


@dataclass(frozen=True, slots=True)
class Rectifier:
    """Undistortion of one camera: maps computed once, ``rectify`` per frame."""

    camera: CameraModel
    K_rect: np.ndarray  # [3, 3] intrinsics of the rectified image (same size as the camera's)
    map1: np.ndarray = field(repr=False)  # cv2.remap maps (CV_16SC2 + CV_16UC1: fixed point, fast)
    map2: np.ndarray = field(repr=False)

    def rectify(self, image: np.ndarray) -> np.ndarray:
        """[H, W(, C)] image of the distorted camera → the same in the rectified camera (bilinear,
        black outside the sensor)."""
        self._check(image)
        return cv2.remap(image, self.map1, self.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def rectify_depth(self, depth: np.ndarray) -> np.ndarray:
        """[H, W] depth registered to the distorted image → rectified (nearest, 0 outside)."""
        self._check(depth)
        return cv2.remap(depth, self.map1, self.map2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)

    def _check(self, image: np.ndarray) -> None:
        if image.shape[:2] != (self.camera.height, self.camera.width):
            raise InvalidInputError(
                f"image is {image.shape[1]}×{image.shape[0]}, its CameraInfo says {self.camera.width}×{self.camera.height}"
            )


def rectified_K(camera: CameraModel, new_K: str = "same") -> np.ndarray:
    """The rectified camera's intrinsics [3, 3] (module docstring: ``same``, ``alpha0``, ``projection``)."""
    if new_K not in NEW_K_CHOICES:
        raise InvalidInputError(f"new_K must be one of {NEW_K_CHOICES}, got {new_K!r}")
    size = (camera.width, camera.height)
    if new_K == "same" or not camera.distorted:
        return camera.K.copy()
    if new_K == "projection":
        if camera.P is None or not np.any(camera.P):
            raise InvalidInputError("new_K='projection' needs CameraInfo.p, which is all zeros in this log")
        return np.asarray(camera.P, np.float64)[:3, :3].copy()
    if camera.distortion_model == "equidistant":
        return cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
            camera.K, camera.D[:4], size, np.eye(3), balance=0.0
        ).astype(np.float64)
    K_new, _ = cv2.getOptimalNewCameraMatrix(camera.K, camera.D, size, 0.0, size)
    return K_new.astype(np.float64)


def make_rectifier(camera: CameraModel, new_K: str = "same") -> Rectifier:
    """Undistortion maps of ``camera`` to a pinhole camera with ``rectified_K(camera, new_K)``."""
    K_rect = rectified_K(camera, new_K)
    size = (camera.width, camera.height)
    if camera.distortion_model == "equidistant" and camera.distorted:
        m1, m2 = cv2.fisheye.initUndistortRectifyMap(camera.K, camera.D[:4], np.eye(3), K_rect, size, cv2.CV_16SC2)
    else:
        m1, m2 = cv2.initUndistortRectifyMap(camera.K, camera.D, np.eye(3), K_rect, size, cv2.CV_16SC2)
    return Rectifier(camera, K_rect, m1, m2)
