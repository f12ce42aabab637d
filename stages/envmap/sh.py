"""Real spherical harmonics on the lat-long grid: projection, the clamped-cosine
convolution, windows, evaluation and error estimates.

Basis (docs/conventions.md, "Spherical harmonics"): real, orthonormal SH in the dome frame
with polar axis +Y, ``cos θ = d_y`` and azimuth ``φ = atan2(d_x, d_z)`` (the lat-long
longitude), ``Y_l0 = N̄_l0 P̄_l(cos θ)``, ``Y_l,m>0 = √2 P̄_lm cos(mφ)``,
``Y_l,m<0 = √2 P̄_l|m| sin(|m|φ)``, no Condon-Shortley phase; coefficients ordered by l,
then m = -l..l (index l² + l + m).

The projection is the same texel sum as the exact bake methods (``L_lm = Σ L_ij
Y_lm(d_ij) Ω_j``, separable: an rfft along each row, then associated Legendre functions
per row); irradiance is ``E_lm = A_l w_l L_lm`` (Ramamoorthi & Hanrahan 2001).

Windows ``w_l``: ``none``; ``hann`` ``(1 + cos(π l / (n + 1))) / 2``; ``lanczos``
``sinc(l / (n + 1))``; ``auto`` narrows a Hann window (cut-off from 4(n+1) down by 10%
steps) until the result is non-negative on the output grid, as Filament's cmgen does.

References
----------
Ramamoorthi & Hanrahan, *An Efficient Representation for Irradiance Environment Maps*,
SIGGRAPH 2001; Sloan, *Stupid Spherical Harmonics Tricks*, GDC 2008 (windowing);
Filament ``cmgen`` (``--sh-window``).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from stages.envmap import latlong

WINDOWS = ("none", "hann", "lanczos", "auto")

#: Degree to which the map is projected for error estimates (A_l l^2 |L_l| is negligible past it).
ESTIMATE_DEGREE = 64
PEAK_GRID = (64, 32)  # where tail_errors takes the peak of E (a lower bound of the true peak)


def cosine_lobe(l: int) -> float:
    """A_l, the SH coefficients of the clamped cosine (docs/conventions.md, "Spherical harmonics").

    >>> [round(cosine_lobe(l), 6) for l in range(3)]
    [3.141593, 2.094395, 0.785398]
    """
    if l == 0:
        return math.pi
    if l == 1:
        return 2.0 * math.pi / 3.0
    if l % 2:
        return 0.0
    return (2.0 * math.pi * (-1) ** (l // 2 - 1) / ((l + 2) * (l - 1))
            * math.factorial(l) / (2**l * math.factorial(l // 2) ** 2))


def legendre(n: int, x: np.ndarray) -> np.ndarray:
    """Orthonormal associated Legendre functions P̄_lm(x), (n+1, n+1, len(x)); [l, m], m <= l.

    Normalised so that ``P̄_lm(cos θ) · {1, √2 cos mφ, √2 sin mφ}`` are orthonormal on the
    sphere; the standard stable three-term recursion in l.
    """
    x = np.asarray(x, dtype=np.float64)
    s = np.sqrt(np.maximum(0.0, 1.0 - x * x))
    P = np.zeros((n + 1, n + 1, x.size))
    P[0, 0] = 1.0 / math.sqrt(4.0 * math.pi)
    for m in range(1, n + 1):
        P[m, m] = math.sqrt((2 * m + 1) / (2 * m)) * s * P[m - 1, m - 1]
    for m in range(0, n):
        P[m + 1, m] = math.sqrt(2 * m + 3) * x * P[m, m]
    for m in range(0, n + 1):
        for l in range(m + 2, n + 1):
            a = math.sqrt((4 * l * l - 1) / (l * l - m * m))
            b = math.sqrt(((l - 1) ** 2 - m * m) / (4 * (l - 1) ** 2 - 1))
            P[l, m] = a * (x * P[l - 1, m] - b * P[l - 2, m])
    return P


def project(L: np.ndarray, n: int) -> np.ndarray:
    """SH coefficients of lat-long radiance ``L`` (H, W, 3) up to degree ``n``: ((n+1)², 3).

    The texel sum, exactly: per row, the longitude sums Σ_i L cos(mφ_i), Σ_i L sin(mφ_i)
    come from one rfft, so the cost is O(H W log W + H n²).
    """
    H, W, _ = L.shape
    omega = latlong.row_solid_angles(W, H)
    lat = latlong.row_latitudes(H)
    lon0 = latlong.column_longitudes(W)[0]
    F = np.fft.rfft(L, axis=1)  # (H, W//2+1, 3): Σ_i L e^{-2πi k i / W} (numpy's: scipy.fft's import costs more than this)
    m = np.arange(n + 1)
    # φ_i = lon0 - 2π i / W, so Σ_i L e^{i m φ_i} = e^{i m lon0} F[m] for m < W/2+1.
    Fm = np.zeros((H, n + 1, 3), dtype=np.complex128)
    k = min(n + 1, F.shape[1])
    Fm[:, :k] = np.exp(1j * m[:k] * lon0)[None, :, None] * F[:, :k]
    # Harmonics m >= W/2+1 alias on a W-point grid: evaluate them directly.
    if k < n + 1:
        lon = latlong.column_longitudes(W)
        E = np.exp(1j * np.outer(m[k:], lon))  # (n+1-k, W)
        Fm[:, k:] = np.einsum("mw,hwc->hmc", E, L)
    P = legendre(n, np.sin(lat))  # (l, m, H)
    weighted = Fm * omega[:, None, None]  # (H, m, 3)
    C = np.einsum("lmh,hmc->lmc", P, weighted)  # Σ_rows P̄_lm Ω Σ_i L e^{i m φ_i}
    return _pack(C.real, C.imag, n)


def _pack(re: np.ndarray, im: np.ndarray, n: int) -> np.ndarray:
    """(l, m) cosine and sine parts -> ((n+1)², 3) in the order l, m = -l..l."""
    out = np.zeros(((n + 1) ** 2, 3))
    l, m = np.tril_indices(n + 1)
    idx = l * l + l
    out[idx[m == 0]] = re[l[m == 0], 0]
    pos = m > 0
    out[idx[pos] + m[pos]] = np.sqrt(2.0) * re[l[pos], m[pos]]
    out[idx[pos] - m[pos]] = np.sqrt(2.0) * im[l[pos], m[pos]]
    return out


def _unpack(E_lm: np.ndarray, n: int):
    """Inverse of :func:`_pack` without the √2: (cos part, sin part), each (l, m, 3)."""
    a = np.zeros((n + 1, n + 1, 3))
    b = np.zeros((n + 1, n + 1, 3))
    l, m = np.tril_indices(n + 1)
    idx = l * l + l
    a[l[m == 0], 0] = E_lm[idx[m == 0]]
    pos = m > 0
    a[l[pos], m[pos]] = np.sqrt(2.0) * E_lm[idx[pos] + m[pos]]
    b[l[pos], m[pos]] = np.sqrt(2.0) * E_lm[idx[pos] - m[pos]]
    return a, b


def window(n: int, kind: str, cutoff: float | None = None) -> np.ndarray:
    """Window weights w_l for l = 0..n."""
    l = np.arange(n + 1, dtype=np.float64)
    c = float(cutoff if cutoff is not None else n + 1)
    if kind == "none":
        return np.ones(n + 1)
    if kind == "hann":
        return np.where(l < c, 0.5 * (1.0 + np.cos(np.pi * l / c)), 0.0)
    if kind == "lanczos":
        return np.sinc(l / c)
    raise ValueError(f"unknown SH window {kind!r}; valid: {', '.join(WINDOWS)}")


def irradiance_coefficients(L_lm: np.ndarray, n: int, w: np.ndarray) -> np.ndarray:
    """E_lm = A_l w_l L_lm for degrees 0..n."""
    scale = np.concatenate([[cosine_lobe(l) * w[l]] * (2 * l + 1) for l in range(n + 1)])
    return L_lm[: (n + 1) ** 2] * scale[:, None]


def evaluate_grid(E_lm: np.ndarray, n: int, width: int, height: int):
    """E at the lat-long texel centres and the two poles: ((H, W, 3), north, south).

    Separable: contract over l per m first, then over m with cos/sin of the longitudes.
    """
    lat = latlong.row_latitudes(height)
    lon = latlong.column_longitudes(width)
    P = legendre(n, np.concatenate([np.sin(lat), [1.0, -1.0]]))  # (l, m, rows + 2)
    a, b = _unpack(E_lm, n)
    Ga = np.einsum("lmr,lmc->rmc", P, a)
    Gb = np.einsum("lmr,lmc->rmc", P, b)
    m = np.arange(n + 1)
    cos, sin = np.cos(np.outer(lon, m)), np.sin(np.outer(lon, m))  # (W, m)
    E = np.einsum("wm,rmc->rwc", cos, Ga) + np.einsum("wm,rmc->rwc", sin, Gb)
    return E[:height], E[height, 0], E[height + 1, 0]


def _degree_norms(L_lm: np.ndarray, deg: int) -> np.ndarray:
    """‖L_l‖ per degree l = 0..deg and channel: (deg + 1, 3)."""
    return np.array([np.sqrt((L_lm[l * l:(l + 1) ** 2] ** 2).sum(axis=0)) for l in range(deg + 1)])


def sh_irradiance(L: np.ndarray, width: int, height: int, order: int = 2, window_kind: str = "none",
            L_lm: np.ndarray | None = None):
    """Diffuse map from order-``order`` SH; returns (E, north, south, info).

    ``L_lm``: the map's coefficients to ``order`` or beyond, when the caller has them
    (``auto`` projects to degree 64 anyway); the first (order+1)² are used.

    ``info`` holds the coefficients (``L_lm``, ``E_lm``), the window used (and the Hann
    cut-off chosen by ``auto``), the error estimates and how many texels were clamped.
    """
    if order < 0:
        raise ValueError(f"SH order must be >= 0, got {order}")
    L_lm = project(L, order) if L_lm is None else L_lm[: (order + 1) ** 2]
    kind, cutoff = window_kind, None
    if window_kind == "auto":
        kind, w = "none", window(order, "none")
        E_lm = irradiance_coefficients(L_lm, order, w)
        E, north, south = evaluate_grid(E_lm, order, width, height)
        c = 4.0 * (order + 1)
        while min(E.min(), north.min(), south.min()) < 0 and c > 0.5:
            kind, cutoff = "hann", c
            w = window(order, "hann", c)
            E_lm = irradiance_coefficients(L_lm, order, w)
            E, north, south = evaluate_grid(E_lm, order, width, height)
            c *= 0.9
    else:
        w = window(order, window_kind)
        E_lm = irradiance_coefficients(L_lm, order, w)
        E, north, south = evaluate_grid(E_lm, order, width, height)
    negative = int((E < 0).any(axis=-1).sum())
    np.maximum(E, 0.0, out=E)
    north, south = np.maximum(north, 0.0), np.maximum(south, 0.0)
    info = {"order": order, "window": kind, "cutoff": cutoff, "clamped_texels": negative,
            "L_lm": L_lm, "E_lm": E_lm}
    return E, north, south, info


@lru_cache(maxsize=4)
def _bound_past(degree: int) -> float:
    """sqrt(Σ_{l > degree} A_l² (2l+1)/4π): the Cauchy-Schwarz factor of the SH tail of E
    past ``degree`` for a map whose power past that degree is known (A_l ~ l^-5/2)."""
    ls = np.arange(degree + 1, 20000)
    even = ls % 2 == 0
    lg = np.array([math.lgamma(l + 1) - l * math.log(2) - 2 * math.lgamma(l / 2 + 1) for l in ls[even]])
    A = 2 * math.pi / ((ls[even] + 2) * (ls[even] - 1)) * np.exp(lg)
    return float(np.sqrt((A**2 * (2 * ls[even] + 1) / (4 * math.pi)).sum()))


def tail_errors(part_lm: np.ndarray, part_norm2: np.ndarray, full_lm: np.ndarray, n: int,
                peak: np.ndarray | None = None, w: np.ndarray | None = None) -> tuple[float, float]:
    """(RMS, max) relative error of E when a map part keeps only its degrees <= n, each
    degree l scaled by the window ``w[l]`` (None: 1, no window).

    ``part_lm``: the part's SH coefficients to the estimate's degree D; ``part_norm2``:
    its squared L2 norm (Σ L² Ω per channel), for the power past D; ``full_lm``: the
    whole map's, for the scale. With f_l = 1 - w_l for l <= n and 1 past n, RMS: Parseval,
    ``sqrt(Σ_l (A_l f_l)² ‖L_l‖²)`` relative to the RMS of E. Max (Cauchy-Schwarz):
    ``Σ_{l<=D} A_l |f_l| ‖L_l‖ √((2l+1)/4π) + bound_past(D) √(‖L‖² - Σ_{l<=D} ‖L_l‖²)``
    over the peak of E on a 64x32 grid (at most the true peak; :func:`peak_of` gives it,
    pass it as ``peak`` when calling for several orders), worst channel.
    """
    deg = int(round(math.sqrt(part_lm.shape[0]))) - 1
    A = np.abs([cosine_lobe(l) for l in range(deg + 1)])
    f = np.ones(deg + 1)
    f[: n + 1] = 0.0 if w is None else 1.0 - np.asarray(w, dtype=np.float64)[: n + 1]
    per_l, full_l = _degree_norms(part_lm, deg), _degree_norms(full_lm, deg)
    tail_rms = np.sqrt((((A * f)[:, None] * per_l) ** 2).sum(axis=0))
    rms = tail_rms / np.maximum(np.sqrt(((A[:, None] * full_l) ** 2).sum(axis=0)), 1e-300)
    g = np.sqrt((2 * np.arange(deg + 1) + 1) / (4 * math.pi))
    cs = ((A * np.abs(f) * g)[:, None] * per_l).sum(axis=0)
    past = _bound_past(deg) * np.sqrt(np.maximum(part_norm2 - (per_l**2).sum(axis=0), 0.0))
    peak = peak_of(full_lm) if peak is None else peak
    mx = np.where(peak > 0, (cs + past) / np.maximum(peak, 1e-300), 0.0)
    return float(rms.max()), float(mx.max())


def peak_of(L_lm: np.ndarray) -> np.ndarray:
    """The peak of E on the :data:`PEAK_GRID` normals from radiance coefficients, per channel."""
    deg = int(round(math.sqrt(L_lm.shape[0]))) - 1
    E, north, south = evaluate_grid(L_lm * lobe_vector(deg)[:, None], deg, *PEAK_GRID)
    return np.maximum(E.max(axis=(0, 1)), np.maximum(north, south))


def norm2(L: np.ndarray) -> np.ndarray:
    """Σ L² Ω per channel: the map's squared L2 norm on the sphere."""
    omega = latlong.row_solid_angles(L.shape[1], L.shape[0])
    return np.einsum("hwc,h->c", L * L, omega)


def basis(d: np.ndarray, n: int) -> np.ndarray:
    """The real SH basis of this module (polar axis +Y, φ = atan2(x, z)) up to degree ``n``
    at unit directions ``d`` (M, 3): ((n+1)², M), index l² + l + m.

    >>> Y = basis(np.array([[0.0, 1.0, 0.0]]), 1)
    >>> [round(float(v), 6) for v in Y[:, 0]]
    [0.282095, 0.0, 0.488603, 0.0]
    """
    d = np.asarray(d, dtype=np.float64)
    P = legendre(n, np.clip(d[:, 1], -1.0, 1.0))  # (l, m, M)
    phi = np.arctan2(d[:, 0], d[:, 2])
    out = np.empty(((n + 1) ** 2, len(d)))
    root2 = np.sqrt(2.0)
    for m in range(n + 1):
        if m == 0:
            for l in range(n + 1):
                out[l * l + l] = P[l, 0]
            continue
        c, s = root2 * np.cos(m * phi), root2 * np.sin(m * phi)
        for l in range(m, n + 1):
            out[l * l + l + m] = P[l, m] * c
            out[l * l + l - m] = P[l, m] * s
    return out


def lobe_vector(n: int) -> np.ndarray:
    """A_l repeated over each degree's 2l + 1 coefficients, ((n+1)²,)."""
    return np.repeat([cosine_lobe(l) for l in range(n + 1)], [2 * l + 1 for l in range(n + 1)])
