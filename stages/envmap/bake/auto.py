"""``auto``: the exact bake unless an approximation within the tolerance is cheaper.

The decision is made in microseconds from the grid sizes, before any estimate runs, by a
cost model of each path (:func:`predicted_seconds`, fitted on the 2-core machine the
benchmarks run on; ``python -m bench.run --only fast`` prints predicted against measured):

1. The exact ``fft`` costs ``t_fft``. An approximation needs its error estimated first,
   from a projection of the map to degree :data:`stages.envmap.sh.ESTIMATE_DEGREE`
   (and, for hybrid, the sun/sky split and the remainder's projection). Estimating is
   only tried while its predicted cost stays within :data:`ESTIMATE_SHARE` of ``t_fft``,
   so a failed estimate costs at most that share on top of the exact bake, and where the
   exact bake is the cheaper path the default *is* the exact bake (1k maps at the
   default 256x128: the projection alone costs more than fft).
2. Candidates, cheapest first: SH order 2, 4, 8, hybrid (exact sun + SH 8 remainder).
   Each one's error is estimated without the exact bake:

   * relative RMS of E over the sphere, by Parseval over the SH tail past the order;
   * relative max, by a bound that does not undershoot (:func:`stages.envmap.sh.tail_errors`): the
     Cauchy-Schwarz bound of the tail to the estimate's degree, ``Σ_l A_l ‖L_l‖
     √((2l+1)/4π)``, plus the part past that degree bounded from the power the projection
     did not capture, over the peak of E on a grid (a lower bound of the true peak).

   A candidate is chosen when both are within ``tolerance`` (default 0.5%). The max is
   what the 0.5% per-vertex floor of ``run`` means; it is conservative by 1.2-10x on the
   shared HDRs (tests/test_bake.py), so auto errs toward the exact bake.

The choice, the predicted costs, the estimates of every candidate tried and the reason
are returned in ``info``.
"""

from __future__ import annotations

import numpy as np

# spherical_harmonics and hybrid are imported where an estimate is made: a fresh process that
# bakes exactly (the default at the default size) does not import them
from stages.envmap.bake import fft

#: Bump when the numbers this method returns change.
VERSION = 3

DEFAULT_TOLERANCE = 5e-3
CANDIDATES = (("sh", 2), ("sh", 4), ("sh", 8), ("hybrid", 8))
#: Estimating may cost at most this share of the predicted exact bake.
ESTIMATE_SHARE = 0.25

# Cost model (seconds), fitted on the benchmark machine (2 cores, AMD EPYC): each term is
# an operation count times the time one operation took there.
_FFT = {"base": 0.007, "pair_freq": 2.2e-9, "texel": 5e-9, "window_triple": 8e-9, "prefix_texel": 5.5e-8}
_PROJECT = {"base": 0.040, "texel": 80e-9}  # projection to ESTIMATE_DEGREE, with the peak of E
_SPLIT_TEXEL = 170e-9  # sources.split, O(n) since its quantiles are selected, not sorted: 47-164 ns a texel
_SH_EVAL = {"base": 0.002, "coefficient_texel": 0.3e-9}


def predicted_seconds(h_in: int, w_in: int, width: int, height: int) -> dict:
    """Predicted run time (s) of each path for a ``w_in`` x ``h_in`` map and a ``width`` x
    ``height`` diffuse map, from the sizes alone (microseconds to compute): ``fft``,
    ``project`` (one projection to the estimate's degree), ``split`` and ``sh_eval`` (order 8)."""
    pair_freq, window_cols = fft.work(h_in, w_in, width, height)
    texels = h_in * w_in
    return {
        "fft": (_FFT["base"] + _FFT["pair_freq"] * pair_freq + _FFT["texel"] * texels
                + _FFT["window_triple"] * height * window_cols * h_in
                + (_FFT["prefix_texel"] * texels if window_cols else 0.0)),
        "project": _PROJECT["base"] + _PROJECT["texel"] * texels,
        "split": _SPLIT_TEXEL * texels,
        "sh_eval": _SH_EVAL["base"] + _SH_EVAL["coefficient_texel"] * 81 * width * height,
    }


def estimate(L: np.ndarray, candidates=CANDIDATES, state: dict | None = None) -> list[dict]:
    """Estimated (rms, max) error of each candidate (cheapest first). ``state`` keeps the
    projections and the split for the bake of the one chosen."""
    from stages.envmap import sh
    from stages.envmap.sources import split

    state = {} if state is None else state
    out = []
    for method, order in candidates:
        if "full" not in state:
            state["full"] = sh.project(L, sh.ESTIMATE_DEGREE)
            state["full_norm2"] = sh.norm2(L)
            state["peak"] = sh.peak_of(state["full"])
        if method == "sh":
            rms, mx = sh.tail_errors(state["full"], state["full_norm2"], state["full"], order, state["peak"])
        else:
            if "parts" not in state:
                state["parts"] = split(L)
                state["rem"] = sh.project(state["parts"][2], sh.ESTIMATE_DEGREE)
            rms, mx = sh.tail_errors(state["rem"], sh.norm2(state["parts"][2]), state["full"], order, state["peak"])
        out.append({"method": method, "order": order, "rms": rms, "max": mx})
    return out


def bake_auto(L: np.ndarray, width: int, height: int, tolerance: float = DEFAULT_TOLERANCE):
    """Diffuse map by the cheapest path within ``tolerance``; returns (E, north, south, info)."""
    h_in, w_in, _ = L.shape
    cost = predicted_seconds(h_in, w_in, width, height)
    budget = ESTIMATE_SHARE * cost["fft"]
    spent, tried, state = 0.0, [], {}
    for method, order in CANDIDATES:
        step = 0.0 if "full" in state else cost["project"]
        if method == "hybrid" and "parts" not in state:
            step += cost["split"] + cost["project"]
        if spent + step + cost["sh_eval"] > budget:
            break
        spent += step
        c = estimate(L, [(method, order)], state)[0]
        tried.append(c)
        if c["rms"] <= tolerance and c["max"] <= tolerance:
            if method == "sh":
                from stages.envmap import sh

                E, north, south, info = sh.sh_irradiance(L, width, height, order, "none", state["full"])
                name = f"sh order {order}"
            else:
                from stages.envmap.bake import hybrid

                E, north, south, info = hybrid.bake_hybrid(L, width, height, order, state["parts"], state["rem"])
                name = f"hybrid (SH {order} remainder)"
            reason = (f"{name}: estimated error {c['rms']:.2%} RMS, at most {c['max']:.2%} max "
                      f"<= tolerance {tolerance:.2%}")
            info.update({"chosen": method, "chosen_order": order, "estimated_rms": c["rms"],
                         "estimated_max": c["max"], "reason": reason, "candidates": tried,
                         "predicted_s": cost})
            return E, north, south, info
    E, north, south = fft.bake_fft(L, width, height)
    if tried:
        best = min(tried, key=lambda c: max(c["rms"], c["max"]))
        reason = (f"fft (exact): no approximation tried was within {tolerance:.2%} (best: {best['method']} "
                  f"order {best['order']}, {best['rms']:.2%} RMS, at most {best['max']:.2%} max)")
    else:
        reason = (f"fft (exact): the cheapest path (predicted {cost['fft'] * 1e3:.0f} ms; estimating an "
                  f"approximation's error alone would take {(cost['project'] + cost['sh_eval']) * 1e3:.0f} ms)")
    return E, north, south, {"chosen": "fft", "chosen_order": None, "estimated_rms": 0.0,
                             "estimated_max": 0.0, "reason": reason, "candidates": tried, "predicted_s": cost}


bake_auto.version = VERSION


def summary(info: dict, L) -> str:
    """The ``bake`` command's method line: what auto chose and why."""
    return f"auto -> {info['reason']}"
