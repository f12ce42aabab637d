"""Analytic identities and orientation, through the whole CLI from a USD file."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import read_primvar
from scenes import sphere_scene
from stages.envmap import latlong
from validation import analytic


def world_normals(layer, path="/World/Sphere"):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(layer))
    prim = stage.GetPrimAtPath(path)
    n = np.array(UsdGeom.PrimvarsAPI(prim).GetPrimvar("normals").Get(), dtype=np.float64)
    m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))[:3, :3]
    n = n @ np.linalg.inv(m).T
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test_constant_dome_gives_pi_L(tmp_path, run_cli):
    """White furnace through USD: intensity 2, exposure 1 -> L = 4 -> E = 4π, Lo = 4ρ."""
    scene = sphere_scene(tmp_path, np.ones((64, 128, 3)) * 0 + 1.0,
                         dome_attrs={"inputs:intensity": 2.0, "inputs:exposure": 1.0})
    code, out, err = run_cli("run", scene, "--resolution", "64x32")
    assert code == 0, err
    E, _ = read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere")
    Lo, _ = read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere", "ibl:radiance")
    # The texel sum of a constant differs from π by the midpoint rule in latitude, worst
    # at the poles: 1.28/H² (0.5% at H = 16, 3.1e-4 at H = 64, measured).
    bound = 1.3 / 64**2
    assert np.abs(E / (4 * np.pi) - 1).max() < bound
    assert np.abs(Lo / (4 * 0.5) - 1).max() < bound


def test_untextured_dome_gives_pi(tmp_path, run_cli):
    scene = sphere_scene(tmp_path, None)
    assert run_cli("run", scene)[0] == 0
    E, _ = read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere")
    assert np.abs(E / np.pi - 1).max() < 1e-4


def test_upper_hemisphere_dome(tmp_path, run_cli):
    """L = 1 above the horizon only: E(N) = π(1 + N·up)/2 (Y-up)."""
    L = np.zeros((256, 512, 3))
    L[:128] = 1.0
    scene = sphere_scene(tmp_path, L)
    assert run_cli("run", scene)[0] == 0
    E, _ = read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere")
    expect = analytic.upper_hemisphere(world_normals(tmp_path / "scene.ibl.usd"), [0, 1, 0])
    # Bound: quadrature (~1e-4 of π) plus bilinear lookup of the 256x128 map (~1e-3 of π).
    assert np.abs(E[:, 1] - expect).max() < 2e-3 * np.pi


def one_texel(u, v, W=128, H=64, value=1.0e4):
    L = np.zeros((H, W, 3))
    i, j = int(u * W), int(v * H)
    L[j, i] = value
    d = latlong.texel_directions(W, H)[j, i]
    return L, d, value * latlong.row_solid_angles(W, H)[j]


# Where each local dome axis lands in the world (rows: images of local +X, +Y, +Z),
# written out by hand from docs/conventions.md, "Dome orientation" rather than computed by the code under test.
IDENTITY = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
ZUP = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # domeOffset +90° about X: +Y -> +Z, +Z -> -Y
ROT_Y90 = [[0, 0, -1], [0, 1, 0], [1, 0, 0]]  # rotateY 90: +Z -> +X, +X -> -Z

# (case id, scene kwargs, texel (u, v), local->world frame of the dome)
ORIENTATION_CASES = [
    ("yup-domelight-+X", {}, (0.25, 0.5), IDENTITY),
    ("yup-domelight-near-top", {}, (0.5, 0.05), IDENTITY),
    ("yup-domelight-centre", {}, (0.5, 0.5), IDENTITY),
    ("zup-domelight1-near-top", {"up_axis": "Z", "schema": "DomeLight_1"}, (0.3, 0.05), ZUP),
    ("zup-domelight1-centre", {"up_axis": "Z", "schema": "DomeLight_1"}, (0.5, 0.5), ZUP),
    ("zup-legacy-domelight-no-offset", {"up_axis": "Z"}, (0.3, 0.05), IDENTITY),
    ("rotated-dome-rotY90", {"dome_rotate": (0, 90, 0)}, (0.5, 0.5), ROT_Y90),
    ("rotated-mesh-rotZ90", {"mesh_rotate": (0, 0, 90)}, (0.25, 0.5), IDENTITY),
]


@pytest.mark.parametrize("case,kwargs,uv,frame", ORIENTATION_CASES, ids=[c[0] for c in ORIENTATION_CASES])
def test_one_bright_texel_lights_the_vertex_facing_it(tmp_path, run_cli, case, kwargs, uv, frame):
    """A bright texel at a known (u, v) lights exactly the vertex whose world normal points there."""
    L, d_local, peak = one_texel(*uv)
    target = d_local @ np.asarray(frame, dtype=np.float64)
    scene = sphere_scene(tmp_path, L, n_lon=128, n_lat=64, **kwargs)
    code, _, err = run_cli("run", scene)
    assert code == 0, err
    layer = tmp_path / "scene.ibl.usd"
    E, _ = read_primvar(layer, "/World/Sphere")
    N = world_normals(layer)
    lit = int(np.argmax(E[:, 0]))
    # The brightest vertex is the one nearest the texel direction (vertex spacing 2.8°).
    assert lit == int(np.argmax(N @ target)) or N[lit] @ target > np.cos(np.radians(2.0)), (case, N[lit], target)
    # The whole lobe is L Ω max(0, N·d): within 1% of its peak at every vertex
    # (bilinear lookup of the kink at the terminator is the largest term).
    assert np.abs(E[:, 0] - peak * np.maximum(0, N @ target)).max() < 0.01 * peak
