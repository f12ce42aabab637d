"""The defaults a user sees in ``--help`` and gets from the Python API, spelled once.

No heavy imports: the CLI reads these without loading numpy or USD.
"""

from schemas import COLOR_SPACE as DEFAULT_WORKING_SPACE

#: The linear working spaces (``--color-space``): every colour the pipeline computes is in
#: one of these; :mod:`stages.images.color` holds their primaries (tested to agree).
WORKING_SPACES = ("lin_rec709_scene", "lin_ap1_scene", "lin_ap0_scene", "lin_rec2020_scene",
                  "lin_p3d65_scene", "lin_adobergb_scene", "lin_ciexyzd65_scene")
assert DEFAULT_WORKING_SPACE in WORKING_SPACES

#: Diffuse-map (width, height). Measured (README, "Diffuse-map size"): bilinear lookup of
#: a 256x128 map differs from the exact texel sum by <= 0.05% RMS on all nine shared HDRs.
RESOLUTION = (256, 128)
#: ``auto``'s largest relative RMS (and max) error of E over the sphere, and ``validate
#: --update-refs``'s relative RMS tolerance.
TOLERANCE = 5e-3
#: Lat-long maps wider than this are reduced, power-preserving, while they are read
#: (stages.envmap.radiance explains the choice).
MAX_MAP_WIDTH = 4096
#: ``validate``: Mitsuba samples per vertex, and the most vertices validated (a fixed subset).
VALIDATE_SPP = 4096
VALIDATE_MAX_POINTS = 1000

#: Largest diffuse-map side and texel count ``--resolution`` accepts. A bake holds E as
#: float64 (24 bytes a texel: 201 MB at 4096x2048) plus, for fft, kernel spectra of the
#: same order; larger maps buy nothing for a smooth irradiance function.
MAX_RESOLUTION = (4096, 2048)
#: Largest ``--sh-order`` (the degree ``auto`` projects to for its estimates).
MAX_SH_ORDER = 64
#: ``--max-map-width`` range: below 64 columns a dome is not an environment.
MIN_MAP_WIDTH, MAX_MAP_WIDTH_LIMIT = 64, 65536
#: Largest render side (the OpenGL limit drivers commonly give; the context's own
#: GL_MAX_RENDERBUFFER_SIZE is checked too) and pixel count (1.1 GB of float32 RGBA).
MAX_RENDER_SIDE = 16384
MAX_RENDER_PIXELS = 8192 * 8192
#: Largest ``validate --spp`` and ``--image-spp``.
MAX_SPP = 1 << 20
