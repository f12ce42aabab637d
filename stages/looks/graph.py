"""Material inputs as values over texture space: constants, or fields of the texture
coordinates built from images and the math between them.

Both UsdPreviewSurface networks (``UsdUVTexture``) and MaterialX node graphs (``image``,
``tiledimage``, ``multiply``, ``mix``, ...) reduce to these: every input of a surface is a
:class:`Const` or a :class:`Field`, and the arithmetic of the diffuse albedo (e.g.
``base · base_color · (1 − metalness)``) is done on them with :func:`combine`. A field is
sampled exactly at each vertex's texture coordinates (bilinear per image, then the math:
the value a renderer's shading graph gives there) and baked onto a texel grid for
per-pixel renders.

Images are decoded once per run (:class:`Images`): integer images through a lookup table
of their levels into float32, in parallel threads (OpenImageIO releases the GIL).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from stages.common.defaults import DEFAULT_WORKING_SPACE
from stages.images import color
from stages.looks import uv as uv_texture


@dataclass(frozen=True, eq=False)
class Const:
    """A constant input: value (C,) float64 (C = 1 for a float, 3 for a colour)."""

    value: np.ndarray

    @property
    def channels(self) -> int:
        return len(self.value)


@dataclass(frozen=True, eq=False)
class Field:
    """An input that varies over texture space: ``fn(st (n, 2)) -> (n, C)``, the texture
    coordinate primvar it reads, the images it samples (decoded on first use:
    :meth:`Images.prefetch` decodes them in parallel first) and a function giving the
    resolution of its finest image (for baking). ``texture`` describes the image, wrap and
    scale/bias when the field is one image and nothing else (a per-pixel render samples it
    exactly then). ``grid(W, H)`` gives the same values as :meth:`sample` at the texel
    centres of a W×H grid, (H·W, C) row 0 at the top, straight from the images' texels
    where the grid divides every image (None where it does not: then they are sampled)."""

    fn: Callable
    channels: int
    size_fn: Callable
    st_name: str = "st"
    texture: Callable | None = None
    images: tuple = ()
    st_fallback: tuple = (0.0, 0.0)  # the coordinates where the mesh lacks the st primvar
    grid: Callable | None = None

    @property
    def resolution(self) -> tuple[int, int]:
        return self.size_fn()

    def sample(self, st: np.ndarray) -> np.ndarray:
        return self.fn(np.asarray(st, dtype=np.float64).reshape(-1, 2))

    def bake(self, max_side: int = 2048) -> np.ndarray:
        """The field at the texel centres of a grid of its resolution (at most
        ``max_side``): (H, W, C) float32, row 0 at t = 1 (the top), as images are stored."""
        W, H = self.resolution
        k = max(1, -(-max(W, H) // max_side))
        W, H = max(1, W // k), max(1, H // k)
        values = self.grid(W, H) if self.grid is not None else None
        if values is not None:
            return np.asarray(values, dtype=np.float32).reshape(H, W, -1)
        s = (np.arange(W) + 0.5) / W
        t = 1.0 - (np.arange(H) + 0.5) / H
        st = np.stack(np.meshgrid(s, t), axis=-1).reshape(-1, 2)
        return self.sample(st).reshape(H, W, -1).astype(np.float32)


Value = Const | Field


def broadcast(v: np.ndarray, channels: int) -> np.ndarray:
    """A (n, c) array as (n, channels): a single channel is repeated, extra ones dropped."""
    if v.shape[-1] == channels:
        return v
    if v.shape[-1] == 1:
        return np.repeat(v, channels, axis=-1)
    return v[..., :channels]


def combine(fn: Callable, *args: Value, channels: int | None = None) -> Value:
    """``fn`` of the arguments' values (each (n, C) arrays, or (1, C) for constants): a
    Const if every argument is one, else a Field over their common texture coordinates."""
    fields = [a for a in args if isinstance(a, Field)]
    if not fields:
        out = np.asarray(fn(*[a.value[None, :] for a in args]), dtype=np.float64)
        return Const(out.reshape(-1))
    st_names = {f.st_name for f in fields}

    def sample(st):
        return np.asarray(fn(*[a.sample(st) if isinstance(a, Field) else a.value[None, :] for a in args]))

    def size():
        return max((f.resolution for f in fields), key=lambda r: r[0] * r[1])

    def grid(W, H):
        values = []
        for a in args:
            g = (a.grid(W, H) if a.grid is not None else None) if isinstance(a, Field) else a.value[None, :]
            if g is None:
                return None
            values.append(g)
        return np.asarray(fn(*values))

    c = channels or max(a.channels for a in args)
    return Field(sample, c, size, st_name=sorted(st_names)[0], images=tuple(i for f in fields for i in f.images),
                 st_fallback=fields[0].st_fallback, grid=grid)


def scaled(v: Value, factor: Value) -> Value:
    """``v · factor`` for a constant ``factor``, keeping a one-image field one image (its
    scale and bias multiplied), so a per-pixel render still samples the image exactly."""
    if isinstance(v, Field) and isinstance(factor, Const) and v.texture is not None:
        f = broadcast(factor.value[None, :], v.channels)[0]
        base = v.texture

        def texture():
            t = dict(base())
            t["scale"] = tuple(np.asarray(t["scale"], float)[:3] * f) + tuple(t["scale"][3:])
            t["bias"] = tuple(np.asarray(t["bias"], float)[:3] * f) + tuple(t["bias"][3:])
            return t

        fn, grid = v.fn, v.grid

        def scaled_grid(W, H):
            g = grid(W, H) if grid is not None else None
            return None if g is None else g * f

        return Field(lambda st: fn(st) * f, v.channels, v.size_fn, v.st_name, texture, v.images, v.st_fallback,
                     scaled_grid)
    return combine(lambda a, b: a * broadcast(b, a.shape[-1]), v, factor)


def scalar(v: Value) -> Value:
    """The first channel of ``v``."""
    return combine(lambda a: a[..., :1], v, channels=1)


def as_colour(v: Value) -> Value:
    """``v`` as three channels (a float repeated)."""
    return combine(lambda a: broadcast(a, 3), v, channels=3)


@dataclass(frozen=True, eq=False)
class Texture:
    """A decoded texture: its stored levels (or float32 values), the float32 table decoding
    them (None for float files) into linear values of ``space``, and its alpha (or None).
    Samples are summed in float32 (relative error ~1e-7: the primvars are float32)."""

    raw: np.ndarray
    lut: np.ndarray | None
    alpha: np.ndarray | None
    space: str

    @property
    def size(self) -> tuple[int, int]:
        return self.raw.shape[1], self.raw.shape[0]

    def linear(self) -> np.ndarray:
        """Every texel decoded, (H, W, C) float32 (for per-pixel textures)."""
        return self.raw.astype(np.float32) if self.lut is None else self.lut[self.raw]


@dataclass(eq=False)
class Images:
    """Textures decoded once per run: ``(path, colour space, want alpha)`` -> :class:`Texture`.

    Inside ``with images.decoding():`` requests given to :meth:`prefetch` are decoded in
    background threads (OpenImageIO releases the GIL), and :meth:`get` waits only for the
    image it asks for, so sampling one texture overlaps decoding the next. Image libraries'
    own messages on stderr (libpng, libjpeg) are captured meanwhile: a failure is the one
    IblError line, a warning is returned by :meth:`decoding`'s list."""

    decoded: dict = field(default_factory=dict)
    _pool: object = field(default=None, repr=False)

    @contextlib.contextmanager
    def decoding(self):
        from stages.common.capture import captured_stderr

        said: list[str] = []
        with captured_stderr() as out:
            self._pool = False  # started by the first prefetch (a cached run decodes nothing)
            try:
                yield said
            finally:
                pool, self._pool = self._pool, None
                if pool:
                    pool.shutdown(wait=True, cancel_futures=True)
                for key, v in list(self.decoded.items()):
                    if not isinstance(v, Texture):
                        del self.decoded[key]  # cancelled or failed: decoded again if asked for
        said += [ln for ln in " ".join(out).splitlines() if ln.strip()]

    def prefetch(self, requests) -> None:
        """Start decoding ``[(path, space, alpha)]`` not yet decoded."""
        if self._pool is None:
            return
        for r in dict.fromkeys(requests):
            if r not in self.decoded:
                if self._pool is False:
                    import os
                    from concurrent.futures import ThreadPoolExecutor

                    self._pool = ThreadPoolExecutor(os.cpu_count() or 1)
                self.decoded[r] = self._pool.submit(_decode, *r)

    def get(self, path: str, space: str, alpha: bool = False) -> Texture:
        key = (path, space, alpha)
        v = self.decoded.get(key)
        if v is None:
            if self._pool:
                v = self.decoded[key] = self._pool.submit(_decode, *key)
            elif self._pool is False:  # inside decoding(), nothing prefetched: stderr is captured already
                v = _decode(*key)
            else:
                from stages.common.capture import captured_stderr

                with captured_stderr():
                    v = _decode(*key)
        if not isinstance(v, Texture):
            v = v.result()
        self.decoded[key] = v
        return v


def _decode(path: str, space: str, alpha: bool) -> Texture:
    from stages.images import io as image_io

    raw, a, bits = image_io.read_texture(path, want_alpha=alpha)
    if space == "auto":
        info = image_io.probe(path)
        space = color.canonical(info.color_space) if info.color_space else (
            "srgb_rec709_scene" if bits else "lin_rec709_scene")
    if bits:  # the levels' decoded values
        lut = color.decode_transfer(np.arange(1 << bits) / ((1 << bits) - 1), space).astype(np.float32)
        return Texture(raw, lut, a, color.linear_of(space))
    return Texture(color.decode_transfer(raw, space).astype(np.float32), None, a, color.linear_of(space))


def image_field(images: Images, path: str, space: str, channels: int, wrap_s: str = "repeat", wrap_t: str = "repeat",
                scale=(1.0, 1.0, 1.0, 1.0), bias=(0.0, 0.0, 0.0, 0.0), st_name: str = "st", pick: int | None = None,
                tiling=(1.0, 1.0), offset=(0.0, 0.0), working: str = DEFAULT_WORKING_SPACE,
                alpha: bool = False, st_fallback=(0.0, 0.0)) -> Field:
    """One image as a field: texel · scale + bias, channel ``pick`` (or all, repeated or cut
    to ``channels``), its primaries converted into ``working`` for colours; ``tiling`` and
    ``offset`` map st first (MaterialX ``tiledimage``). Decoded when first sampled."""
    scale, bias = np.asarray(scale, float), np.asarray(bias, float)
    tiling, offset = np.asarray(tiling, float), np.asarray(offset, float)

    def finish(v, tex):
        v = v[:, pick:pick + 1] if pick is not None else v
        v = broadcast(v, channels)
        if channels == 3 and tex.raw.shape[2] >= 3:
            m = color.primaries_matrix(tex.space, working)
            if not np.allclose(m, np.eye(3), rtol=0, atol=1e-12):
                v = v @ m.T.astype(v.dtype)
        return v

    def fn(st):
        tex = images.get(path, space, alpha)
        return finish(uv_texture.sample(tex.raw, st * tiling + offset, wrap_s, wrap_t, scale, bias, tex.lut), tex)

    def grid(W, H):
        tex = images.get(path, space, alpha)
        Wt, Ht = tex.size
        if np.any(tiling != 1) or np.any(offset != 0) or Wt % W or Ht % H:
            return None
        c = min(tex.raw.shape[2], 3)
        v = uv_texture.block_centres(tex.raw[..., :c], Wt // W, Ht // H, tex.lut).reshape(-1, c)
        if np.any(scale[:c] != 1) or np.any(bias[:c] != 0):
            v = v * scale[:c].astype(np.float32) + bias[:c].astype(np.float32)
        return finish(v, tex)

    def size():
        return images.get(path, space, alpha).size

    simple = None
    if pick is None and channels == 3 and np.all(tiling == 1) and np.all(offset == 0):
        def simple():
            tex = images.get(path, space, alpha)
            return {"texture": tex, "color_space": tex.space, "wrap_s": wrap_s, "wrap_t": wrap_t,
                    "scale": tuple(scale), "bias": tuple(bias)}
    return Field(fn, channels, size, st_name=st_name, texture=simple, images=((path, space, alpha),),
                 st_fallback=tuple(st_fallback), grid=grid)


#: The surface inputs a renderer reads, by our canonical names, with UsdPreviewSurface's
#: fallbacks (OpenUSD, *UsdPreviewSurface Specification*): roughness is perceptual (GGX
#: α = roughness²), ``specular_color`` is the F0 of the specular workflow, ``specular``
#: the specular lobe's weight (standard_surface, open_pbr).
SURFACE_DEFAULTS = {
    "base_color": (0.18, 0.18, 0.18), "metallic": (0.0,), "roughness": (0.5,), "specular": (1.0,),
    "specular_color": (1.0, 1.0, 1.0), "use_specular_workflow": (0.0,), "ior": (1.5,), "clearcoat": (0.0,),
    "clearcoat_roughness": (0.01,), "clearcoat_color": (1.0, 1.0, 1.0), "opacity": (1.0,), "transmission": (0.0,),
    "transmission_color": (1.0, 1.0, 1.0), "thin_walled": (0.0,),
}


#: The range each surface input's constant must lie in (lo, hi; None: unbounded; ior: above
#: 0, its formula divides by 1 + ior and a non-positive index has no meaning). A look outside
#: its model's range is refused with one line naming the material and input (docs/cli.md).
SURFACE_RANGES = {
    "base_color": (0.0, None), "metallic": (0.0, 1.0), "roughness": (0.0, 1.0), "specular": (0.0, None),
    "specular_color": (0.0, None), "use_specular_workflow": (0.0, 1.0), "ior": (1e-6, None), "clearcoat": (0.0, 1.0),
    "clearcoat_roughness": (0.0, 1.0), "clearcoat_color": (0.0, None), "opacity": (0.0, 1.0), "transmission": (0.0, 1.0),
    "transmission_color": (0.0, 1.0), "thin_walled": (0.0, 1.0),
}


def check_surface(surface) -> None:
    """Refuse a surface whose constant inputs are not finite or outside :data:`SURFACE_RANGES`
    (an IblError naming the material and the input): no NaN or infinity can reach a render."""
    from stages.common.errors import IblError

    for name, v in surface.params.items():
        if not isinstance(v, Const) or name not in SURFACE_RANGES:
            continue
        lo, hi = SURFACE_RANGES[name]
        x = np.asarray(v.value, np.float64)
        if not np.isfinite(x).all() or (lo is not None and (x < lo).any()) or (hi is not None and (x > hi).any()):
            span = f"within [{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]" \
                if name != "ior" else "a positive number"
            raise IblError(f"material {surface.material}: input {name} = {', '.join(f'{c:g}' for c in x)} is not "
                           f"{'finite' if not np.isfinite(x).all() else span}")


@dataclass(eq=False)
class Surface:
    """A bound material reduced to what lighting needs: the ``model`` it came from
    (``UsdPreviewSurface``, ``standard_surface``, ``open_pbr_surface``), the material's
    path, each input of :data:`SURFACE_DEFAULTS` as a Const or Field, the normal map (a
    Field of tangent-space vectors, or None), the diffuse albedo ρ its model implies
    (docs/conventions.md, "Materials"), an alpha cut-out and notes on what was not read."""

    model: str
    material: str
    params: dict
    diffuse_albedo: Value
    normal_map: Field | None = None
    cutout: tuple | None = None  # (opacity Field, threshold): fragments below it are discarded
    notes: list = field(default_factory=list)
    baked: dict = field(default_factory=dict, repr=False)  # per-pixel images made for this surface

    def param(self, name: str) -> Value:
        return self.params.get(name, Const(np.asarray(SURFACE_DEFAULTS[name], float)))

    def f0(self) -> Value:
        """The base specular lobe's normal-incidence reflectance F0 (3 channels), by model
        (docs/conventions.md, "Specular"): UsdPreviewSurface's specular workflow takes
        specularColor; otherwise a dielectric ``((1 − ior)/(1 + ior))²`` (times specular
        weight and colour for standard_surface / open_pbr_surface, untinted for
        UsdPreviewSurface) mixed towards the base colour by metalness."""
        workflow = self.param("use_specular_workflow")
        if self.model == "UsdPreviewSurface" and isinstance(workflow, Const) and workflow.value[0] >= 0.5:
            return as_colour(self.param("specular_color"))
        ior = self.param("ior")
        dielectric = combine(lambda i: ((1 - i[..., :1]) / (1 + i[..., :1])) ** 2, ior, channels=1)
        if self.model != "UsdPreviewSurface":
            dielectric = combine(lambda d, w, c: d[..., :1] * w[..., :1] * broadcast(c, 3), dielectric,
                                 self.param("specular"), self.param("specular_color"), channels=3)
        return combine(lambda d, b, m: broadcast(d, 3) + (broadcast(b, 3) - broadcast(d, 3)) * m[..., :1], dielectric,
                       self.param("base_color"), self.param("metallic"), channels=3)

    @property
    def has_specular(self) -> bool:
        """Whether the surface reflects anything specularly (a specular weight above 0, or metal)."""
        spec, metal = self.param("specular"), self.param("metallic")
        return not (isinstance(spec, Const) and spec.value.max() <= 0 and isinstance(metal, Const)
                    and metal.value.max() <= 0)


@dataclass
class SpecularParams:
    """What the pixel renderer's specular lobe reads for one mesh: F0 (3,) and perceptual
    roughness as constants, or ``texture`` (H, W, 4) float32 holding both per texel (F0 rgb,
    roughness a; st (0, 0) at the lower left, repeating) with the texture coordinates per
    element of ``st_interpolation``; the clearcoat weight and roughness and the transmission
    (constants)."""

    f0: np.ndarray | None
    roughness: float | None
    texture: np.ndarray | None = None
    st: np.ndarray | None = None
    st_interpolation: str = "constant"
    clearcoat: float = 0.0
    clearcoat_roughness: float = 0.01
    #: Transmission (standard_surface / open_pbr): its weight, tint (3,), whether the surface
    #: is a thin wall rather than the skin of a solid, and the index of refraction
    #: (docs/specular.md, "Transmission"); constants.
    transmission: float = 0.0
    transmission_color: tuple = (1.0, 1.0, 1.0)
    thin_walled: bool = False
    ior: float = 1.5


@dataclass(eq=False)
class MeshMaterial:
    """One mesh's look: ρ (3,) or (k, 3) per element of ``albedo_interpolation`` (linear
    in ``albedo_color_space``), where it came from, the surface (None without a readable
    material), and the texture ρ varies with for per-pixel renders (a
    ``usd_material.AlbedoTexture``, or None), made when first asked for: a vertex-mode run
    never decodes a texel it does not sample."""

    albedo: np.ndarray
    albedo_interpolation: str
    albedo_source: str
    albedo_color_space: str = DEFAULT_WORKING_SPACE
    texture_fn: Callable | None = None
    surface: Surface | None = None
    specular_fn: Callable | None = None
    normal_fn: Callable | None = None
    _texture: object = field(default=None, repr=False)
    _specular: object = field(default=None, repr=False)
    _normal: object = field(default=None, repr=False)

    @property
    def normal_map(self):
        """The surface's normal map for per-pixel renders (a ``bind.NormalTexture``: signed
        tangent-space normals on a texel grid, with the mesh's texture coordinates), or None;
        made when first asked for."""
        if self._normal is None and self.normal_fn is not None:
            self._normal = self.normal_fn() or False
        return self._normal or None

    @property
    def albedo_texture(self):
        if self._texture is None and self.texture_fn is not None:
            self._texture = self.texture_fn()
        return self._texture

    @property
    def specular(self) -> SpecularParams | None:
        """The specular lobe's inputs (None without a surface: displayColor or the 0.18
        default is lit as diffuse only), made when first asked for."""
        if self._specular is None and self.specular_fn is not None:
            self._specular = self.specular_fn()
        return self._specular


def constant_material(rho=(0.18, 0.18, 0.18), source: str = "default 0.18") -> MeshMaterial:
    """A mesh lit with a constant albedo ρ (linear Rec.709)."""
    return MeshMaterial(np.asarray(rho, dtype=np.float64), "constant", source)
