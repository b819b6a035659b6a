"""The matcher interface: query ↔ render pixel correspondences, numpy in, numpy out.

Every matcher takes two uint8 RGB images of one size (the query frame and the map render at the
coarse pose) and an optional render mask, and returns pixel pairs in OpenCV pixel-centre
coordinates of the full-resolution images, most confident first. Detection may run at reduced
resolution (``MatcherConfig.resize_max_px``); coordinates are mapped back with
u = (u' + 0.5) / s − 0.5, the inverse of the resize rule of ARCHITECTURE.md §3.

The torch matchers (``xfeat_lighterglue``, ``xfeat_mnn_torch``) live in ``models/xfeat.py`` and
reach ``make_matcher`` through the ``ride.matchers`` entry points, so the core never imports torch
(ARCHITECTURE.md §2); the default ``xfeat_mnn`` runs on onnxruntime.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from ride.errors import ConfigError, InvalidInputError, ModelUnavailableError
from ride.hints import unknown_name_error
from ride.validation import validate_mask, validate_rgb

MIN_IMAGE_SIDE_PX = 32  # XFeat's backbone works on 32-px blocks; smaller images are rejected for all


@dataclass(frozen=True, slots=True)
class Matches:
    uv_query: np.ndarray  # [M, 2] float32 px in the query image (OpenCV pixel centres)
    uv_render: np.ndarray  # [M, 2] float32 px in the rendered image
    scores: np.ndarray  # [M] float32 in [0, 1], higher = more confident

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @staticmethod
    def empty() -> Matches:
        return Matches(np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32))

    @staticmethod
    def best_first(uv_query: np.ndarray, uv_render: np.ndarray, scores: np.ndarray) -> Matches:
        """Matches as float32, ordered by decreasing score (stable), scores clipped to [0, 1]."""
        scores = np.clip(np.asarray(scores, np.float32).reshape(-1), 0.0, 1.0)
        order = np.argsort(-scores, kind="stable")
        return Matches(
            np.ascontiguousarray(np.asarray(uv_query, np.float32).reshape(-1, 2)[order]),
            np.ascontiguousarray(np.asarray(uv_render, np.float32).reshape(-1, 2)[order]),
            np.ascontiguousarray(scores[order]),
        )


@runtime_checkable
class Matcher(Protocol):
    name: str

    def match(self, query: np.ndarray, render: np.ndarray, render_mask: np.ndarray | None = None) -> Matches:
        """query, render: uint8 [H, W, 3] RGB; render_mask: bool [H, W], True where the render has a
        surface. Render keypoints where the mask is False are dropped before matching."""
        ...


@dataclass(frozen=True, slots=True, kw_only=True)
class MatcherConfig:
    max_keypoints: int = 2048  # per image, SIFT and ORB
    resize_max_px: int | None = 480  # detect with the longer image side at most this (px); None = full res.
    # 480 vs full res on 640x480: same accuracy, 30% less time (docs/RESULTS.md)
    sift_ratio: float = 0.8  # Lowe ratio: keep if d1 / d2 < ratio (L2)
    orb_ratio: float = 0.8  # Lowe ratio on Hamming distances
    mutual_check: bool = True  # SIFT / ORB: keep only mutual nearest neighbours
    xfeat_top_k: int | None = None  # XFeat keypoints per image; None = the matcher's own default:
    # 4096 for MNN (cost ~ flat in top_k; chosen on validation worlds),
    # 1024 for LighterGlue (cost ∝ top_k²: 300 ms at 2048). docs/method.md
    xfeat_detection_threshold: float = 0.05  # XFeat keypoint heatmap threshold (its default)
    xfeat_min_cossim: float = 0.82  # XFeat MNN: minimum descriptor cosine similarity (its default)
    lighterglue_min_score: float = 0.1  # LighterGlue match confidence threshold (its default)
    torch_threads: int | None = None  # intra-op threads during a torch matcher's call; None = leave torch's
    onnx_threads: int | None = None  # intra-op threads of an onnxruntime matcher's session (xfeat_mnn);
    # None = onnxruntime's default (one per physical core)
    refine_lk: bool = True  # refine render points to sub-pixel by Lucas–Kanade on the query patch
    lk_window_px: int = 11  # LK window side (odd), full-resolution px
    lk_max_shift_px: float = 4.0  # a refinement that fails or moves the render point farther drops the match
    lk_contrast_px: float = 8.0  # LK on both images after local contrast normalisation at this σ (px), so
    # that the camera's exposure and white balance need not be the map's; 0 = raw intensities

    def __post_init__(self) -> None:
        if not 8 <= self.max_keypoints <= 100_000:
            raise ConfigError(f"matcher.max_keypoints must be in [8, 100000], got {self.max_keypoints}")
        if self.resize_max_px is not None and not MIN_IMAGE_SIDE_PX <= self.resize_max_px <= 16384:
            raise ConfigError(
                f"matcher.resize_max_px must be None or in [{MIN_IMAGE_SIDE_PX}, 16384] px, got {self.resize_max_px}"
            )
        for key in ("sift_ratio", "orb_ratio"):
            v = getattr(self, key)
            if not 0 < v <= 1:
                raise ConfigError(f"matcher.{key} must be in (0, 1], got {v}")
        if self.xfeat_top_k is not None and not 8 <= self.xfeat_top_k <= 100_000:
            raise ConfigError(f"matcher.xfeat_top_k must be None or in [8, 100000], got {self.xfeat_top_k}")
        if not 0 < self.xfeat_detection_threshold < 1:
            raise ConfigError(
                f"matcher.xfeat_detection_threshold must be in (0, 1), got {self.xfeat_detection_threshold}"
            )
        if not -1 <= self.xfeat_min_cossim < 1:
            raise ConfigError(f"matcher.xfeat_min_cossim must be in [-1, 1), got {self.xfeat_min_cossim}")
        if not 0 <= self.lighterglue_min_score < 1:
            raise ConfigError(f"matcher.lighterglue_min_score must be in [0, 1), got {self.lighterglue_min_score}")
        if self.torch_threads is not None and not 1 <= self.torch_threads <= 256:
            raise ConfigError(f"matcher.torch_threads must be None or in [1, 256], got {self.torch_threads}")
        n = self.onnx_threads
        if n is not None and (not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= 256):
            raise ConfigError(f"matcher.onnx_threads must be None or an int in [1, 256], got {self.onnx_threads!r}")
        if self.lk_window_px % 2 != 1 or not 5 <= self.lk_window_px <= 51:
            raise ConfigError(f"matcher.lk_window_px must be odd and in [5, 51], got {self.lk_window_px}")
        if not 0 < self.lk_max_shift_px <= 32:
            raise ConfigError(f"matcher.lk_max_shift_px must be in (0, 32] px, got {self.lk_max_shift_px}")
        if not (np.isfinite(self.lk_contrast_px) and 0 <= self.lk_contrast_px <= 64):
            raise ConfigError(f"matcher.lk_contrast_px must be in [0, 64] px (0 = off), got {self.lk_contrast_px}")


# name → (module, class) of the core's matchers; imported on demand so that "sift" never touches
# the XFeat module. xfeat_mnn runs on onnxruntime (no torch).
_REGISTRY: dict[str, tuple[str, str]] = {
    "xfeat_mnn": ("ride.reloc.matching.xfeat_onnx", "XFeatMNNOnnxMatcher"),
    "sift": ("ride.reloc.matching.opencv", "SiftMatcher"),
    "orb": ("ride.reloc.matching.opencv", "OrbMatcher"),
}
# Matchers other packages contribute (pyproject.toml): the torch XFeat matchers of models/xfeat.py,
# xfeat_mnn_torch (the parity reference of xfeat_mnn, tests/reloc/test_xfeat_onnx.py) and
# xfeat_lighterglue. The entry point's object is the matcher class, called with the MatcherConfig.
MATCHER_ENTRY_POINTS = "ride.matchers"


def _contributed() -> dict[str, importlib.metadata.EntryPoint]:
    return {
        ep.name: ep for ep in importlib.metadata.entry_points(group=MATCHER_ENTRY_POINTS) if ep.name not in _REGISTRY
    }


MATCHER_NAMES: tuple[str, ...] = tuple(_REGISTRY) + tuple(sorted(_contributed()))
# Chosen by `ride reloc eval` on the synthetic route and icl_livingroom1 (docs/RESULTS.md):
# the most accurate within the 150 ms front-end budget.
DEFAULT_MATCHER = "xfeat_mnn"


def make_matcher(name: str, config: MatcherConfig | None = None) -> Matcher:
    """Build the matcher called ``name`` (one of ``MATCHER_NAMES``); models load here, once. A
    contributed matcher whose extra is not installed is a ModelUnavailableError naming it."""
    config = config or MatcherConfig()
    if name in _REGISTRY:
        module, cls = _REGISTRY[name]
        return getattr(importlib.import_module(module), cls)(config)
    ep = _contributed().get(name)
    if ep is None:
        raise unknown_name_error("matcher", name, MATCHER_NAMES)
    try:
        factory = ep.load()
    except ModuleNotFoundError as e:
        extra = ep.extras[0] if ep.extras else "xfeat"
        raise ModelUnavailableError(
            f"matcher {name!r} needs the '{extra}' extra (no module {e.name!r}): pip install -e '.[{extra}]'"
        ) from None
    return factory(config)


def validate_pair(query: np.ndarray, render: np.ndarray, render_mask: np.ndarray | None) -> None:
    """Check the matcher inputs (``ride.validation``); raises InvalidInputError quoting shapes
    and dtypes."""
    validate_rgb(query, "query", min_side_px=MIN_IMAGE_SIDE_PX)
    validate_rgb(render, "render", min_side_px=MIN_IMAGE_SIDE_PX)
    if query.shape != render.shape:
        raise InvalidInputError(f"query {query.shape} and render {render.shape} must have the same size")
    if render_mask is not None:
        validate_mask(render_mask, render.shape[:2], "render_mask")


def detection_size(H: int, W: int, max_px: int | None, multiple: int = 1) -> tuple[int, int]:
    """(h, w) to detect at: the longer side at most ``max_px``, both sides a multiple of
    ``multiple`` (rounded, at least one multiple). Full size (floored to the multiple) for None."""
    s = 1.0 if max_px is None else min(1.0, max_px / max(H, W))
    h = max(multiple, int(round(H * s / multiple)) * multiple) if s < 1 else (H // multiple) * multiple
    w = max(multiple, int(round(W * s / multiple)) * multiple) if s < 1 else (W // multiple) * multiple
    return h, w


def to_gray(img: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] RGB → uint8 [H, W] luma (OpenCV weights)."""
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def resize_image(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """Resize to (h, w): INTER_AREA when shrinking (anti-aliased), the identity at full size."""
    if img.shape[:2] == (h, w):
        return img
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def to_full_res(uv: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Detection-resolution pixels [N, 2] → full resolution: u = (u' + 0.5) / s − 0.5."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if sx == 1.0 and sy == 1.0:
        return uv
    return np.stack([(uv[:, 0] + 0.5) / sx - 0.5, (uv[:, 1] + 0.5) / sy - 0.5], axis=1)


def in_mask(uv: np.ndarray, mask: np.ndarray | None, H: int, W: int) -> np.ndarray:
    """[N] bool: the pixel nearest to each full-resolution uv [N, 2] lies inside the H × W image
    and, where ``mask`` [H, W] is given, is True in it."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    uv = np.where(np.isfinite(uv).all(axis=1, keepdims=True), uv, -1.0)  # NaN / inf: outside
    j = np.rint(np.clip(uv[:, 0], -1, W)).astype(np.int64)
    i = np.rint(np.clip(uv[:, 1], -1, H)).astype(np.int64)
    ok = (j >= 0) & (j < W) & (i >= 0) & (i < H)
    if mask is not None:
        ok[ok] = mask[i[ok], j[ok]]
    return ok


LK_LEVELS = 1  # one pyramid level above full resolution: initial errors up to ~2 windows
LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)  # iterations, px


CONTRAST_FLOOR = 2.0  # grey levels: the local deviation below which a region counts as flat (noise)
CONTRAST_GAIN = 48.0  # grey levels per local standard deviation in the normalised image


def local_contrast(gray: np.ndarray, sigma_px: float) -> np.ndarray:
    """uint8 [H, W]: (I − Gσ∗I) / (√(Gσ∗(I − Gσ∗I)²) + floor), mapped to 128 ± 48 per deviation.
    An affine change of intensity (exposure, gain, white balance on one channel) leaves it nearly
    unchanged wherever the image has texture at the scale σ, which is where LK has windows."""
    x = np.float32(gray)
    d = cv2.subtract(x, cv2.GaussianBlur(x, (0, 0), sigma_px))
    sd = cv2.sqrt(cv2.GaussianBlur(cv2.multiply(d, d), (0, 0), sigma_px))
    n = cv2.divide(d, cv2.add(sd, CONTRAST_FLOOR))
    return cv2.addWeighted(n, CONTRAST_GAIN, n, 0.0, 128.0, dtype=cv2.CV_8U)  # rounds and saturates


def refine_lk(
    gray_query: np.ndarray,  # [H, W] uint8
    gray_render: np.ndarray,  # [H, W] uint8
    uv_query: np.ndarray,  # [M, 2] px
    uv_render: np.ndarray,  # [M, 2] px, initial guess
    window_px: int,
    max_shift_px: float,
    contrast_px: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel render points: pyramidal Lucas–Kanade tracks the query patch around each fixed
    query point into the render, starting at the matched render point. Detectors that place
    keypoints on a grid (XFeat: its 8×8 cells) are repeatable to only ~1.5 px; this brings the
    pairs to SIFT-like precision for ~2 ms per 1000 matches. Returns (uv_render [M, 2], ok [M]);
    ok is False where LK failed or moved the point more than ``max_shift_px`` (likely outliers).
    With ``contrast_px`` > 0 both images are first normalised by ``local_contrast``: LK assumes the
    same intensities in both, which a camera's exposure relative to the map's breaks."""
    if len(uv_query) == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    if contrast_px > 0:
        gray_query, gray_render = local_contrast(gray_query, contrast_px), local_contrast(gray_render, contrast_px)
    init = np.ascontiguousarray(uv_render, np.float32).reshape(-1, 1, 2)
    out, status, _ = cv2.calcOpticalFlowPyrLK(
        gray_query,
        gray_render,
        np.ascontiguousarray(uv_query, np.float32).reshape(-1, 1, 2),
        init.copy(),
        winSize=(window_px, window_px),
        maxLevel=LK_LEVELS,
        criteria=LK_CRITERIA,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    out = out.reshape(-1, 2).astype(np.float64)
    ok = (status.reshape(-1) == 1) & np.all(np.isfinite(out), axis=1)
    ok &= np.linalg.norm(out - init.reshape(-1, 2), axis=1) <= max_shift_px
    return out, ok


def finish(
    gray_query: np.ndarray,  # [H, W] uint8, full resolution
    gray_render: np.ndarray,  # [H, W] uint8, full resolution
    render_mask: np.ndarray | None,  # [H, W] bool
    uv_query: np.ndarray,  # [M, 2] full-resolution px
    uv_render: np.ndarray,  # [M, 2] full-resolution px
    scores: np.ndarray,  # [M] in [0, 1]
    config: MatcherConfig,
) -> Matches:
    """Common tail of every matcher: optional LK refinement, then the render-mask and in-image
    checks (after refinement, which may move a point, and on the float32 values returned), then
    best-first ordering."""
    uv_query = np.asarray(uv_query, np.float32).reshape(-1, 2)
    uv_render = np.asarray(uv_render, np.float32).reshape(-1, 2)
    scores = np.asarray(scores, np.float32).reshape(-1)
    if config.refine_lk and len(uv_query):
        uv_render, ok = refine_lk(
            gray_query,
            gray_render,
            uv_query,
            uv_render,
            config.lk_window_px,
            config.lk_max_shift_px,
            config.lk_contrast_px,
        )
        uv_query, uv_render, scores = uv_query[ok], uv_render[ok].astype(np.float32), scores[ok]
    H, W = gray_render.shape
    keep = in_mask(uv_render, render_mask, H, W) & in_mask(uv_query, None, H, W)
    return Matches.best_first(uv_query[keep], uv_render[keep], scores[keep])
