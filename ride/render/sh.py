"""Real spherical harmonics to degree 3, with the constants and sign conventions of the INRIA
3DGS code (so maps trained there render with the colours they were trained with)."""

from __future__ import annotations

import numba as nb
import numpy as np

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def sh_basis(dirs: np.ndarray, degree: int) -> np.ndarray:
    """SH basis [N, (degree+1)²] at unit directions dirs [N, 3] (numpy; the reference path)."""
    x, y, z = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    out = [np.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [C2[0] * xy, C2[1] * yz, C2[2] * (2 * zz - xx - yy), C2[3] * xz, C2[4] * (xx - yy)]
    if degree >= 3:
        out += [
            C3[0] * y * (3 * xx - yy),
            C3[1] * xy * z,
            C3[2] * y * (4 * zz - xx - yy),
            C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            C3[4] * x * (4 * zz - xx - yy),
            C3[5] * z * (xx - yy),
            C3[6] * x * (xx - 3 * yy),
        ]
    return np.stack(out, axis=1)


@nb.njit(cache=True, inline="always", nogil=True)
def sh_colour(sh: np.ndarray, x: float, y: float, z: float, c: int) -> float:
    """Colour channel c of one Gaussian's SH coefficients sh [K, 3] at unit direction (x, y, z),
    before the +0.5 offset and clamping."""
    k = sh.shape[0]
    r = C0 * sh[0, c]
    if k > 1:
        r += -C1 * y * sh[1, c] + C1 * z * sh[2, c] - C1 * x * sh[3, c]
    if k > 4:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        r += (
            C2[0] * xy * sh[4, c]
            + C2[1] * yz * sh[5, c]
            + C2[2] * (2 * zz - xx - yy) * sh[6, c]
            + C2[3] * xz * sh[7, c]
            + C2[4] * (xx - yy) * sh[8, c]
        )
        if k > 9:
            r += (
                C3[0] * y * (3 * xx - yy) * sh[9, c]
                + C3[1] * xy * z * sh[10, c]
                + C3[2] * y * (4 * zz - xx - yy) * sh[11, c]
                + C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[12, c]
                + C3[4] * x * (4 * zz - xx - yy) * sh[13, c]
                + C3[5] * z * (xx - yy) * sh[14, c]
                + C3[6] * x * (xx - 3 * yy) * sh[15, c]
            )
    return r
