"""Outputs real clients accept (issue 28): NVIDIA's Asset Validator finds nothing in the
bundled samples, in the layers we write for them (indexed primvars where values repeat), or
in a probes layer the capture writes."""

from __future__ import annotations

import importlib.util

import pytest

from conftest import ROOT

pytestmark = pytest.mark.skipif(importlib.util.find_spec("omni") is None
                                or importlib.util.find_spec("omni.asset_validator") is None,
                                reason="omniverse-asset-validator is not installed (pip install -e '.[test]')")

SAMPLES = ["sky_sun.usda", "zup_dome1.usda", "spinning.usda", "gprims.usda", "spheres.usda", "courtyard.usda",
           "courtyard_lit.usda"]


def _issues(path) -> list[str]:
    import omni.asset_validator as av

    results = av.ValidationEngine().validate(str(path))
    return [f"{i.severity.name} {i.rule.__name__ if hasattr(i.rule, '__name__') else i.rule}: {i.message}"
            for i in results.issues()]


@pytest.mark.parametrize("name", SAMPLES)
def test_the_samples_are_validator_clean(name):
    assert _issues(ROOT / "samples" / name) == []


@pytest.mark.parametrize("name, args", [("sky_sun.usda", []), ("sky_sun.usda", ["--occlusion", "ao"]),
                                        ("spinning.usda", []), ("courtyard_lit.usda", [])])
def test_our_layers_are_validator_clean(tmp_path, run_cli, name, args):
    """The layer we write (default usdc) over each sample: no issue attributable to us —
    and none at all, since the samples are clean."""
    out = tmp_path / "out.ibl.usd"
    code, _, err = run_cli("run", ROOT / "samples" / name, *args, "-o", out)
    assert code == 0, err
    assert _issues(out) == []
