"""Builders for small test scenes (USD + EXR written into a temp dir)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from samples.make_samples import define_dome, define_mesh, new_stage, uv_sphere
from stages.export_maps import write_exr


def sphere_scene(tmp: Path, L: np.ndarray | None, *, up_axis="Y", schema="DomeLight", dome_rotate=None,
                 mesh_rotate=None, n_lon=64, n_lat=32, albedo=(0.5, 0.5, 0.5), name="scene",
                 dome_attrs=None, with_dome=True, normals=True):
    """A unit sphere lit by a dome whose texture is ``L`` (None: untextured)."""
    from pxr import Gf

    tex = None
    if L is not None:
        write_exr(tmp / f"{name}.exr", L)
        tex = f"./{name}.exr"
    path = tmp / f"{name}.usda"
    stage = new_stage(path, up_axis)
    mesh = define_mesh(stage, "/World/Sphere", uv_sphere(n_lon, n_lat), albedo=albedo, normals=normals)
    if mesh_rotate is not None:
        mesh.AddRotateXYZOp().Set(Gf.Vec3f(*mesh_rotate))
    if with_dome:
        dome = define_dome(stage, "/World/Dome", tex, schema=schema)
        if dome_rotate is not None:
            dome.AddRotateXYZOp().Set(Gf.Vec3f(*dome_rotate))
        for k, v in (dome_attrs or {}).items():
            dome.GetPrim().GetAttribute(k).Set(v)
    stage.GetRootLayer().Save()
    return path
