"""Implicit gprims (Sphere, Cube, Cylinder, Cone, Capsule, Plane) -> polygon meshes.

USD's implicit surfaces carry no points, so the scene stage tessellates them here and
lights and renders them like meshes. Sizes and axes follow the UsdGeom schemas (fallbacks
in brackets): Sphere ``radius`` [1]; Cube ``size`` [2] (edge length); Cylinder and
Cylinder_1 ``radius`` [1] (``radiusTop``/``radiusBottom`` for Cylinder_1), ``height`` [2];
Cone ``radius`` [1], ``height`` [2], apex at +height/2; Capsule and Capsule_1 ``radius``
[0.5], ``height`` [1] (the cylinder between the two hemispheres); Plane ``width`` and
``length`` [2], normal +axis. All are centred on the origin, ``axis`` [Z] is the spine.

Surfaces of revolution are built from profiles: polylines of ``(r, z)`` with a normal
``(n_r, n_z)`` at each sample, revolved about the spine. Every profile is its own patch
with its own vertices, so a crease (a cylinder's rim, a cone's base) has one vertex per
side with that side's normal, and smooth parts share vertices. Normals are analytic
(exact for the implicit surface, not averaged from facets) and interpolated per vertex;
faces wind counter-clockwise seen from outside (``rightHanded``).

References
----------
UsdGeom schema documentation (UsdGeomSphere, UsdGeomCube, UsdGeomCylinder(_1),
UsdGeomCone, UsdGeomCapsule(_1), UsdGeomPlane).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Tessellation: segments around the spine, and along a half-circle profile.
AROUND = 64
HALF_CIRCLE = 32

GPRIM_TYPES = ("Sphere", "Cube", "Cylinder", "Cylinder_1", "Cone", "Capsule", "Capsule_1", "Plane")


@dataclass(eq=False)
class Tessellation:
    """Points (n, 3), unit normals per point (n, 3), faceVertexCounts and faceVertexIndices."""

    points: np.ndarray
    normals: np.ndarray
    face_counts: np.ndarray
    face_indices: np.ndarray


def _spine_basis(axis: str) -> np.ndarray:
    """Rows: the world directions of the canonical (u, v, spine) axes (a rotation, det +1)."""
    return {"X": np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0.]]),
            "Y": np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0.]]),
            "Z": np.eye(3)}[axis]


def _revolve(profile: np.ndarray, normal: np.ndarray, around: int) -> Tessellation:
    """Revolve a profile (m, 2) of (r, z) with normals (m, 2) about +z into quads."""
    m = len(profile)
    phi = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    c, s = np.cos(phi), np.sin(phi)
    pts = np.stack([profile[:, :1] * c, profile[:, :1] * s, np.repeat(profile[:, 1:], around, axis=1)], axis=-1)
    nrm = np.stack([normal[:, :1] * c, normal[:, :1] * s, np.repeat(normal[:, 1:], around, axis=1)], axis=-1)
    j, i = np.meshgrid(np.arange(m - 1), np.arange(around), indexing="ij")
    a, b = j * around + i, j * around + (i + 1) % around
    quads = np.stack([a, b, b + around, a + around], axis=-1).reshape(-1, 4)
    pts, nrm = pts.reshape(-1, 3), nrm.reshape(-1, 3)
    # Wind counter-clockwise about the outward normal: flip the patch if it came out inward.
    e1 = pts[quads[:, 2]] - pts[quads[:, 0]]
    e2 = pts[quads[:, 3]] - pts[quads[:, 1]]
    if np.einsum("ij,ij->", np.cross(e1, e2), nrm[quads].sum(axis=1)) < 0:
        quads = quads[:, ::-1]
    return Tessellation(pts, nrm, np.full(len(quads), 4, dtype=np.int64), quads.reshape(-1).astype(np.int64))


def _merge(parts: list[Tessellation]) -> Tessellation:
    offsets = np.cumsum([0] + [len(p.points) for p in parts[:-1]])
    return Tessellation(
        np.concatenate([p.points for p in parts]), np.concatenate([p.normals for p in parts]),
        np.concatenate([p.face_counts for p in parts]),
        np.concatenate([p.face_indices + o for p, o in zip(parts, offsets)]))


def _arc(radius: float, z0: float, theta0: float, theta1: float, n: int):
    """Profile of a circular arc of ``radius`` centred at (0, z0), polar angle θ from +z."""
    t = np.linspace(theta0, theta1, n + 1)
    nrm = np.stack([np.sin(t), np.cos(t)], axis=1)
    nrm[np.abs(nrm[:, 0]) < 1e-15, 0] = 0.0
    return np.stack([radius * nrm[:, 0], z0 + radius * nrm[:, 1]], axis=1), nrm


def _disk(radius: float, z: float, up: bool, around: int) -> Tessellation:
    prof = np.array([[radius, z], [0.0, z]])
    return _revolve(prof, np.array([[0.0, 1.0 if up else -1.0]] * 2), around)


def _frustum(r_bottom: float, r_top: float, height: float, around: int, top_cap: bool = True) -> Tessellation:
    """A (truncated) cone side with closed caps; normals perpendicular to the slant."""
    h = height / 2
    side = np.array([[r_bottom, -h], [r_top, h]])
    n = np.array([height, r_bottom - r_top])
    n = n / np.linalg.norm(n)
    parts = [_revolve(side, np.array([n, n]), around)]
    if r_bottom > 0:
        parts.append(_disk(r_bottom, -h, False, around))
    if top_cap and r_top > 0:
        parts.append(_disk(r_top, h, True, around))
    return _merge(parts)


def sphere(radius: float = 1.0) -> Tessellation:
    prof, nrm = _arc(radius, 0.0, 0.0, np.pi, HALF_CIRCLE)
    return _revolve(prof, nrm, AROUND)


def capsule(radius: float = 0.5, height: float = 1.0) -> Tessellation:
    """Two hemispheres joined by a cylinder of ``height``: one smooth profile."""
    h = height / 2
    top, ntop = _arc(radius, h, 0.0, np.pi / 2, HALF_CIRCLE // 2)
    bottom, nbottom = _arc(radius, -h, np.pi / 2, np.pi, HALF_CIRCLE // 2)
    return _revolve(np.concatenate([top, bottom]), np.concatenate([ntop, nbottom]), AROUND)


def cube(size: float = 2.0) -> Tessellation:
    """Six faces of four vertices each (24 points), so each face has its own normal."""
    h = size / 2
    parts = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            u, v = np.eye(3)[(axis + 1) % 3], np.eye(3)[(axis + 2) % 3]
            corners = np.array([n - u - v, n + u - v, n + u + v, n - u + v]) * h
            order = [0, 1, 2, 3] if sign > 0 else [0, 3, 2, 1]
            parts.append(Tessellation(corners[order], np.tile(n, (4, 1)), np.array([4]), np.arange(4)))
    return _merge(parts)


def plane(width: float = 2.0, length: float = 2.0, axis: str = "Z") -> Tessellation:
    """One quad; ``width`` along X (Z for axis X), ``length`` along Y (Z for axis Y)."""
    n = np.eye(3)["XYZ".index(axis)]
    w = np.eye(3)[2 if axis == "X" else 0] * width / 2
    ln = np.eye(3)[2 if axis == "Y" else 1] * length / 2
    corners = np.array([-w - ln, w - ln, w + ln, -w + ln])
    if np.dot(np.cross(corners[1] - corners[0], corners[2] - corners[0]), n) < 0:
        corners = corners[::-1]
    return Tessellation(corners, np.tile(n, (4, 1)), np.array([4]), np.arange(4))


def tessellate(type_name: str, attrs: dict) -> Tessellation:
    """The mesh of a gprim of ``type_name`` with schema attribute values ``attrs``.

    >>> t = tessellate("Sphere", {"radius": 2.0})
    >>> bool(np.allclose(np.linalg.norm(t.points, axis=1), 2.0))
    True
    """
    axis = str(attrs.get("axis", "Z"))
    if type_name == "Sphere":
        return sphere(float(attrs.get("radius", 1.0)))
    if type_name == "Cube":
        return cube(float(attrs.get("size", 2.0)))
    if type_name == "Plane":
        return plane(float(attrs.get("width", 2.0)), float(attrs.get("length", 2.0)), axis)
    if type_name == "Cylinder":
        r = float(attrs.get("radius", 1.0))
        t = _frustum(r, r, float(attrs.get("height", 2.0)), AROUND)
    elif type_name == "Cylinder_1":
        t = _frustum(float(attrs.get("radiusBottom", 1.0)), float(attrs.get("radiusTop", 1.0)),
                     float(attrs.get("height", 2.0)), AROUND)
    elif type_name == "Cone":
        t = _frustum(float(attrs.get("radius", 1.0)), 0.0, float(attrs.get("height", 2.0)), AROUND, top_cap=False)
    elif type_name in ("Capsule", "Capsule_1"):
        r = float(attrs.get("radius", 0.5))
        if type_name == "Capsule_1":
            rt, rb = float(attrs.get("radiusTop", 0.5)), float(attrs.get("radiusBottom", 0.5))
            if not np.isclose(rt, rb):
                raise ValueError(f"Capsule_1 with radiusTop {rt} != radiusBottom {rb} is not tessellated")
            r = rt
        t = capsule(r, float(attrs.get("height", 1.0)))
    else:
        raise ValueError(f"not an implicit gprim: {type_name}")
    basis = _spine_basis(axis)
    return Tessellation(t.points @ basis, t.normals @ basis, t.face_counts, t.face_indices)


#: Schema attributes read for each type (the ones that change the shape).
SHAPE_ATTRS = {
    "Sphere": ("radius",), "Cube": ("size",), "Plane": ("width", "length", "axis"),
    "Cylinder": ("radius", "height", "axis"), "Cylinder_1": ("radiusTop", "radiusBottom", "height", "axis"),
    "Cone": ("radius", "height", "axis"), "Capsule": ("radius", "height", "axis"),
    "Capsule_1": ("radiusTop", "radiusBottom", "height", "axis"),
}
