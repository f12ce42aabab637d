"""The diffuse-map type: irradiance on a lat-long grid of normals (every bake method returns
one; the occlusion stages make one per bright source), and its bilinear lookup."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages.envmap import latlong


@dataclass(frozen=True, eq=False)
class DiffuseMap:
    """Irradiance on a lat-long grid of normals in the dome frame.

    Attributes
    ----------
    E
        Irradiance (W·m⁻²) at the texel centres, shape (H, W, 3), row 0 nearest +Y.
    north, south
        Irradiance at the exact poles N = +Y and N = -Y, shape (3,).
    method
        Name of the bake method that produced it.
    info
        What the method reports (JSON-able): for ``auto`` the choice and its estimated
        error, for ``sh`` the order, window and coefficients, for ``hybrid`` the split.
    """

    E: np.ndarray
    north: np.ndarray
    south: np.ndarray
    method: str
    info: dict = field(default_factory=dict)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in texels."""
        return self.E.shape[1], self.E.shape[0]

    def closed_rows(self) -> np.ndarray:
        """The rows closed by the exact pole values: (H + 2, W, 3), north first — the grid
        :meth:`lookup` (and the compiled shade kernel) interpolate."""
        W = self.E.shape[1]
        north, south = (np.broadcast_to(p, (1, W, 3)) for p in (self.north, self.south))
        return np.concatenate([north, self.E, south])

    def lookup(self, d: np.ndarray) -> np.ndarray:
        """Bilinear irradiance for dome-frame normal directions ``d`` (..., 3).

        Longitude wraps; in latitude the grid is closed by the exact pole values at
        ``v = 0`` and ``v = 1``, so the lookup is continuous over the poles.
        Returns (..., 3) irradiance (W·m⁻²).
        """
        d = np.asarray(d, dtype=np.float64)
        shape = d.shape[:-1]
        u, v = latlong.direction_to_uv(d.reshape(-1, 3))
        W, H = self.size
        x = u * W - 0.5
        x0 = np.floor(x)
        fx = (x - x0)[:, None]
        i0 = x0.astype(np.int64) % W
        i1 = (i0 + 1) % W
        rows = self.closed_rows()
        nodes = np.concatenate([[-0.5], np.arange(H, dtype=np.float64), [H - 0.5]])
        y = v * H - 0.5
        r0 = np.clip(np.searchsorted(nodes, y, side="right") - 1, 0, H)
        fy = ((y - nodes[r0]) / (nodes[r0 + 1] - nodes[r0]))[:, None]
        top = rows[r0, i0] * (1 - fx) + rows[r0, i1] * fx
        bottom = rows[r0 + 1, i0] * (1 - fx) + rows[r0 + 1, i1] * fx
        return (top * (1 - fy) + bottom * fy).reshape(shape + (3,))
