"""Implicit gprims: tessellated to the schema's size and axis, wound outward, lit like meshes."""

from __future__ import annotations

import numpy as np
import pytest

from stages.usd import gprims

# (type, attrs, analytic surface area)
SHAPES = [
    ("Sphere", {"radius": 1.5}, 4 * np.pi * 1.5**2),
    ("Cube", {"size": 0.7}, 6 * 0.7**2),
    ("Cylinder", {"radius": 0.5, "height": 3.0}, 2 * np.pi * 0.5 * 3.0 + 2 * np.pi * 0.25),
    ("Cylinder_1", {"radiusBottom": 1.0, "radiusTop": 0.5, "height": 2.0},
     np.pi * 1.5 * np.hypot(0.5, 2.0) + np.pi * (1.0 + 0.25)),
    ("Cone", {"radius": 1.0, "height": 2.0}, np.pi * 1.0 * (1.0 + np.hypot(1.0, 2.0))),
    ("Capsule", {"radius": 0.5, "height": 1.0}, 4 * np.pi * 0.25 + 2 * np.pi * 0.5 * 1.0),
    ("Plane", {"width": 3.0, "length": 0.5}, 3.0 * 0.5),
]


def _triangles(t: gprims.Tessellation):
    from stages.geometry.mesh import triangulate

    corners = triangulate(t.face_counts)
    idx = t.face_indices[corners]
    return t.points[idx], t.normals[idx]


@pytest.mark.parametrize("type_name,attrs,area", SHAPES, ids=[s[0] for s in SHAPES])
def test_area_and_outward_winding(type_name, attrs, area):
    t = gprims.tessellate(type_name, attrs)
    p, n = _triangles(t)
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    tri_area = np.linalg.norm(cross, axis=1) / 2
    # Polygons inscribed in circles lose area as 1 - sin(2π/N)/(2π/N): 0.16% at N = 64.
    assert tri_area.sum() == pytest.approx(area, rel=4e-3)
    real = tri_area > 1e-12 * area
    facing = np.einsum("ij,ij->i", cross[real], n[real].sum(axis=1))
    assert (facing > 0).all()  # counter-clockwise about the outward normal: rightHanded
    assert np.allclose(np.linalg.norm(t.normals, axis=1), 1.0)


def test_sphere_normals_are_the_exact_radial_directions():
    t = gprims.tessellate("Sphere", {"radius": 2.0})
    assert np.allclose(t.normals, t.points / 2.0, atol=1e-12)


@pytest.mark.parametrize("axis", ["X", "Y", "Z"])
def test_axis_is_the_spine(axis):
    t = gprims.tessellate("Cylinder", {"radius": 0.25, "height": 4.0, "axis": axis})
    extent = t.points.max(axis=0) - t.points.min(axis=0)
    a = "XYZ".index(axis)
    assert extent[a] == pytest.approx(4.0)
    assert np.delete(extent, a) == pytest.approx([0.5, 0.5])
    cone = gprims.tessellate("Cone", {"axis": axis})
    assert cone.points[:, a].max() == pytest.approx(1.0)  # apex at +height/2


def test_plane_width_and_length_follow_the_schema():
    for axis, w_axis, l_axis in (("Z", 0, 1), ("Y", 0, 2), ("X", 2, 1)):
        t = gprims.tessellate("Plane", {"width": 3.0, "length": 1.0, "axis": axis})
        extent = t.points.max(axis=0) - t.points.min(axis=0)
        assert extent[w_axis] == pytest.approx(3.0) and extent[l_axis] == pytest.approx(1.0)
        assert np.allclose(t.normals, np.eye(3)["XYZ".index(axis)])


def test_capsule_1_with_unequal_radii_is_refused():
    with pytest.raises(ValueError, match="radiusTop"):
        gprims.tessellate("Capsule_1", {"radiusTop": 0.5, "radiusBottom": 0.2})


def _gprim_scene(tmp_path, L):
    from pxr import Gf, Usd, UsdGeom

    from samples.make_samples import define_dome, new_stage, write_exr

    write_exr(tmp_path / "env.exr", L)
    path = tmp_path / "gprims.usda"
    st = new_stage(path)
    define_dome(st, "/World/Dome", "./env.exr")
    ball = UsdGeom.Sphere.Define(st, "/World/Ball")
    ball.CreateRadiusAttr(0.5)
    ball.AddTranslateOp().Set(Gf.Vec3d(2, 1, 0))
    ball.CreateDisplayColorAttr([(0.5, 0.25, 0.125)])
    can = UsdGeom.Cylinder.Define(st, "/World/Can")
    can.CreateAxisAttr("Y")
    can.AddRotateXOp().Set(90.0)
    st.Save()
    return path, Usd


def test_scene_tessellates_with_world_transforms(tmp_path):
    from stages.geometry.mesh import world_points
    from stages.usd.scene import read_scene

    path, _ = _gprim_scene(tmp_path, np.ones((16, 32, 3)))
    scene = read_scene(path)
    ball = next(m for m in scene.meshes if m.path == "/World/Ball")
    assert ball.gprim == "Sphere"
    r = np.linalg.norm(world_points(ball) - [2, 1, 0], axis=1)
    assert np.allclose(r, 0.5)
    can = next(m for m in scene.meshes if m.path == "/World/Can")
    ext = np.ptp(world_points(can), axis=0)
    assert ext == pytest.approx([2.0, 2.0, 2.0])  # height 2 along Y, turned onto Z; radius 1
    assert [p for p, _ in scene.tessellated] == ["/World/Ball", "/World/Can"]


def test_gprims_take_their_display_color(tmp_path):
    import io

    from pipeline.run import RunOptions, run

    path, _ = _gprim_scene(tmp_path, np.ones((16, 32, 3)))
    res = run(RunOptions(scene=path, wants=frozenset({"materials"})), stream=io.StringIO())
    ball, can = res["materials"]["/World/Ball"], res["materials"]["/World/Can"]
    assert ball.albedo_source == "displayColor" and np.allclose(ball.albedo, (0.5, 0.25, 0.125))
    assert can.albedo_source.startswith("default 0.18") and np.allclose(can.albedo, 0.18)


def test_run_lists_gprims_and_writes_no_primvars_on_them(tmp_path, run_cli):
    path, Usd = _gprim_scene(tmp_path, np.ones((16, 32, 3)))
    code, out, err = run_cli("run", path, "-o", tmp_path / "out.usda")
    assert code == 0, err
    assert "gprim /World/Ball: implicit Sphere tessellated" in out
    assert "0 meshes lit" in out
    stage = Usd.Stage.Open(str(tmp_path / "out.usda"))
    assert not stage.GetPrimAtPath("/World/Ball").HasAttribute("primvars:ibl:irradiance")


def test_gprim_sphere_lit_from_plus_x_matches_the_exact_sum(tmp_path):
    """E at the tessellated sphere's vertices equals the texel sum at their normals."""
    from pipeline.run import RunOptions
    from stages.envmap import bake, radiance
    from stages.envmap.bake.brute import irradiance_at
    from stages.geometry.mesh import world_points
    from stages.lighting.shade import shade_mesh
    from stages.usd.scene import read_scene

    L = np.full((16, 32, 3), 0.05)
    L[7:9, 8] = 50.0  # +X
    path, _ = _gprim_scene(tmp_path, L)
    opts = RunOptions(scene=path)
    scene = read_scene(path)
    m = radiance.load_radiance_map(scene.domes[0].texture, "latlong", None, opts.color_space)
    dome = radiance.dome_radiance(scene.domes[0], m, opts.color_space)
    dmap = bake.bake(m.L, (128, 64), "fft")
    ball = next(x for x in scene.meshes if x.path == "/World/Ball")
    E = shade_mesh(ball, [dome], [dmap]).irradiance[0]
    normals = (world_points(ball) - [2, 1, 0]) / 0.5
    exact = irradiance_at(m.L, normals)
    err = E - exact
    # Bilinear lookup of a 128x64 map; the error peaks at the terminator of the 2-texel sun.
    assert np.sqrt((err**2).mean() / (exact**2).mean()) < 0.005
    assert np.abs(err).max() / exact.max() < 0.02
    assert E[normals[:, 0] > 0.9].mean() > 20 * E[normals[:, 0] < -0.9].mean()
