"""The defaults a user sees in ``--help`` and gets from the Python API, spelled once.

No imports: the CLI reads these without loading numpy or USD.
"""

#: Diffuse-map (width, height). Measured (README, "Diffuse-map size"): bilinear lookup of
#: a 256x128 map differs from the exact texel sum by <= 0.05% RMS on all nine shared HDRs.
RESOLUTION = (256, 128)
#: ``auto``'s largest relative RMS (and max) error of E over the sphere, and ``validate
#: --update-refs``'s relative RMS tolerance.
TOLERANCE = 5e-3
#: Lat-long maps wider than this are reduced, power-preserving, while they are read
#: (stages.radiance explains the choice).
MAX_MAP_WIDTH = 4096
#: ``validate``: Mitsuba samples per vertex, and the most vertices validated (a fixed subset).
VALIDATE_SPP = 4096
VALIDATE_MAX_POINTS = 1000
