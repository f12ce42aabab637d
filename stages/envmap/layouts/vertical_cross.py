"""``cubeMapVerticalCross``: a 3-wide x 4-tall grid of square faces. Face pixel (s, t) in
[−1, 1]² (s right, t up) looks along normalize(c + s·r + t·u), with (row, column): c, r, u
as in :data:`CROSS_FACES`; the cross folds continuously, its middle row is the lat-long's
horizon band seen from inside, and the bottom face appears rotated 180°.
dω = ds dt / (1 + s² + t²)^1.5 (docs/conventions.md, "Dome orientation")."""

from __future__ import annotations

import numpy as np

from stages.common.errors import IblError

WRAP_X = False

#: (row, column) -> (c, r, u): face centre, image-right and image-up directions.
CROSS_FACES = {
    (0, 1): ((0, 1, 0), (-1, 0, 0), (0, 0, -1)),
    (1, 0): ((1, 0, 0), (0, 0, 1), (0, 1, 0)),
    (1, 1): ((0, 0, 1), (-1, 0, 0), (0, 1, 0)),
    (1, 2): ((-1, 0, 0), (0, 0, -1), (0, 1, 0)),
    (2, 1): ((0, -1, 0), (-1, 0, 0), (0, 0, 1)),
    (3, 1): ((0, 0, -1), (-1, 0, 0), (0, -1, 0)),
}

_FACES = list(CROSS_FACES.items())
_C = np.array([v[0] for _, v in _FACES], dtype=np.float64)
_R = np.array([v[1] for _, v in _FACES], dtype=np.float64)
_U = np.array([v[2] for _, v in _FACES], dtype=np.float64)
_FACE_ID = np.full((6, 5), -1)  # (row + 1, column + 1) -> face index; -1 off the cross
for _k, ((_r, _c), _) in enumerate(_FACES):
    _FACE_ID[_r + 1, _c + 1] = _k


def pixel_to_direction(width: int, height: int, x: np.ndarray, y: np.ndarray):
    w = width // 3
    col = np.clip(np.floor(x / w).astype(np.int64), -1, 3)
    row = np.clip(np.floor(y / w).astype(np.int64), -1, 4)
    face = _FACE_ID[row + 1, col + 1]
    valid = face >= 0
    f = np.where(valid, face, 0)
    s = 2.0 * (x - col * w) / w - 1.0
    t = 1.0 - 2.0 * (y - row * w) / w
    d = _C[f] + s[..., None] * _R[f] + t[..., None] * _U[f]
    n = np.sqrt((d * d).sum(axis=-1))
    d /= n[..., None]
    dom = np.where(valid, (2.0 / w) ** 2 / n**3, 0.0)
    return d, dom, valid


def direction_to_pixel(width: int, height: int, d: np.ndarray):
    w = width // 3
    x = np.zeros(d.shape[:-1])
    y = np.zeros(d.shape[:-1])
    axis = np.argmax(np.abs(d), axis=-1)
    sign = np.sign(np.take_along_axis(d, axis[..., None], axis=-1)[..., 0])
    for (fr, fc), (c, r, u) in CROSS_FACES.items():
        ca = int(np.flatnonzero(c)[0])
        m = (axis == ca) & (sign == c[ca])
        dc = d[m] @ np.asarray(c, float)
        s = (d[m] @ np.asarray(r, float)) / dc
        t = (d[m] @ np.asarray(u, float)) / dc
        x[m] = fc * w + (np.clip(s, -1, 1) + 1.0) * 0.5 * w
        y[m] = fr * w + (1.0 - np.clip(t, -1, 1)) * 0.5 * w
    return x, y


def solid_angles(width: int, height: int) -> np.ndarray:
    """Exact pixel solid angles: the cube-face rectangle formula atan2(s t, √(1 + s² + t²))."""
    w = width // 3
    e = 2.0 * np.arange(w + 1) / w - 1.0
    F = np.arctan2(e[:, None] * e[None, :], np.sqrt(1.0 + e[:, None] ** 2 + e[None, :] ** 2))
    face = F[1:, 1:] - F[:-1, 1:] - F[1:, :-1] + F[:-1, :-1]  # symmetric in s and t
    out = np.zeros((height, width))
    for (r, c) in CROSS_FACES:
        out[r * w:(r + 1) * w, c * w:(c + 1) * w] = face
    return out


def check_size(width: int, height: int, where: str) -> None:
    if 4 * width != 3 * height or width % 3:
        raise IblError(f"{where}: cubeMapVerticalCross needs a 3:4 image of square faces, got {width}x{height}")


def latlong_size(width: int, height: int) -> tuple[int, int]:
    """90° per face width."""
    face = width // 3
    return 4 * face, 2 * face
