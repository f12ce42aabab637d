"""Validation: independent references our bake and shading are checked against.

Today: closed-form irradiance for the analytic test domes (:mod:`validation.analytic`).
Mitsuba 3 path-traced references come with issue 6.
"""
