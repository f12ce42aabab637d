"""Cameras for the OpenGL renderer: USD cameras, framing a scene's bounds, turntable orbits.

A :class:`Camera` holds world-to-camera and projection matrices (OpenGL conventions:
camera looks down -Z, clip space -1..1). A USD camera's field of view comes from its focal
length and apertures (:func:`camera_from_usd`); without a camera the lit meshes' bounding
box is framed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.common.errors import IblError
from stages.geometry.mesh import time_index, world_points


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: world-to-view and projection matrices (column-vector convention)."""

    view: np.ndarray  # 4x4
    proj: np.ndarray  # 4x4
    source: str  # camera path, or "framed on the bounding box"


def perspective(fov_y: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / np.tan(fov_y / 2.0)
    return np.array([[f / aspect, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]])


def camera_from_usd(cam, aspect: float, time=None) -> Camera:
    """A ``scene.CameraData`` at ``time`` -> :class:`Camera` (USD cameras look down local -Z).

    An image of another aspect than the aperture's is framed by ``cam.conform``, the render
    settings' ``aspectRatioConformPolicy`` (UsdRender): ``expandAperture`` (the fallback, as
    HdCamera's CameraUtilFit) grows the aperture so that all of it is seen, ``cropAperture``
    shrinks it so that the image is filled, ``adjustApertureWidth`` keeps its height,
    ``adjustApertureHeight`` its width; ``adjustPixelAspectRatio`` keeps both (the image
    stretched). The vertical field of view is ``2 atan(vertical aperture / 2f)``.
    """
    l2w = np.asarray(cam.l2w_for(time), dtype=np.float64).T  # USD row-vector -> column-vector
    view = np.linalg.inv(l2w)
    h, v = cam.horizontal_aperture, cam.vertical_aperture
    wider = h / v > aspect  # the aperture is wider than the image
    policy = cam.conform
    if policy == "cropAperture":
        v_ap = v if wider else h / aspect
    elif policy in ("adjustApertureWidth", "adjustPixelAspectRatio"):
        v_ap = v
    elif policy == "adjustApertureHeight":
        v_ap = h / aspect
    else:  # expandAperture
        v_ap = h / aspect if wider else v
    fov = 2.0 * np.arctan(v_ap / (2.0 * cam.focal_length))
    near, far = cam.clipping
    proj = perspective(fov, aspect, near, far)
    if policy == "adjustPixelAspectRatio":  # the whole aperture on the image, each axis its own
        proj[0, 0] = 2.0 * cam.focal_length / h
    return Camera(view, proj, cam.path)


def look_at(eye: np.ndarray, forward: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World-to-view (4x4, column vectors) of a camera at ``eye`` looking along the unit
    ``forward`` with ``up`` (not parallel to it) towards the top of the image: view -Z is
    ``forward``, as OpenGL's."""
    s = np.cross(forward, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, forward)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = s, u, -forward
    view[:3, 3] = -view[:3, :3] @ eye
    return view


def _up(up_axis: str) -> np.ndarray:
    return np.array([0, 0, 1.0]) if up_axis == "Z" else np.array([0, 1.0, 0])


def frame_bounds(lo: np.ndarray, hi: np.ndarray, aspect: float, up_axis: str = "Y",
                 elevation_deg: float = 15.0) -> Camera:
    """A camera looking at the box [lo, hi] from its front (+Z for Y-up, -Y for Z-up),
    raised by ``elevation_deg``, far enough that the box's bounding sphere fits the frame."""
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    fov = np.radians(40.0)
    dist = radius / np.sin(fov / 2) * (1.0 if aspect >= 1 else 1.0 / aspect)
    up = _up(up_axis)
    back = np.array([0, -1.0, 0]) if up_axis == "Z" else np.array([0, 0, 1.0])
    el = np.radians(elevation_deg)
    eye = centre + (np.cos(el) * back + np.sin(el) * up) * dist
    view = look_at(eye, (centre - eye) / np.linalg.norm(centre - eye), up)
    return Camera(view, perspective(fov, aspect, dist / 100, dist * 10), "framed on the lit geometry's bounding box")


def orbit(camera: Camera, centre: np.ndarray, up_axis: str, angle: float) -> Camera:
    """``camera`` turned by ``angle`` (radians, counter-clockwise seen from above) about the
    up axis through ``centre``: one turntable frame. The scene and the dome stay put."""
    k = _up(up_axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rot = np.eye(4)
    rot[:3, :3] = np.eye(3) - np.sin(angle) * K + (1 - np.cos(angle)) * K @ K  # Rodrigues, by -angle
    to, back = np.eye(4), np.eye(4)
    to[:3, 3], back[:3, 3] = centre, -centre
    return Camera(camera.view @ to @ rot @ back, camera.proj, camera.source)


def scene_bounds(meshes, times=(None,)) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box (lo, hi) of ``meshes`` over every time in ``times``."""
    allp = np.concatenate([world_points(m, time_index(m.times, t)) for m in meshes for t in set(times)])
    return allp.min(axis=0), allp.max(axis=0)


def scene_camera(scene, camera_path: str | None, aspect: float, times=(None,)):
    """The camera a render uses: ``camera_path``, else the scene's first camera, else the lit
    geometry's bounding box over ``times`` framed (held still). Returns (camera at a time,
    a note for the run summary or None)."""
    cams = {c.path: c for c in scene.camera_data}
    if camera_path is not None and camera_path not in cams:
        raise IblError(f"{scene.path}: no camera {camera_path} (cameras: {', '.join(cams) or 'none'})")
    data = cams[camera_path] if camera_path is not None else (scene.camera_data or [None])[0]
    if data is not None:
        return (lambda t: camera_from_usd(data, aspect, t)), None
    framed = frame_bounds(*scene_bounds(scene.meshes, times), aspect, scene.up_axis)
    return (lambda t: framed), f"the scene has no camera; {framed.source}"


def light_view_proj(direction: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The orthographic view-projection (4x4, column vectors) of a distant light from the unit
    world ``direction`` towards it, framing the bounding sphere of the box [lo, hi]: its
    clip-space z runs from the sphere's far side (1) to its near side (-1), so a shadow map
    rendered through it holds everything that can cast a shadow into the box."""
    d = np.asarray(direction, np.float64) / max(float(np.linalg.norm(direction)), 1e-300)
    centre = (np.asarray(lo, np.float64) + np.asarray(hi, np.float64)) / 2
    radius = max(float(np.linalg.norm(np.asarray(hi, np.float64) - lo)) / 2, 1e-6)
    helper = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    view = look_at(centre + d * 2 * radius, -d, helper)  # the light looks along -d
    near, far = radius, 3 * radius
    proj = np.diag([1 / radius, 1 / radius, -2 / (far - near), 1.0])
    proj[2, 3] = -(far + near) / (far - near)
    return proj @ view
