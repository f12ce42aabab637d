"""Validation: independent references our bake and shading are checked against.

Closed-form irradiance for the analytic test domes (:mod:`validation.analytic`), Mitsuba 3
path-traced references at the lit vertices and of whole images (:mod:`validation.reference`,
:mod:`validation.image`), our BRDF as a Mitsuba plugin, reports, sweeps and regression
checks (docs/validation.md).
"""
