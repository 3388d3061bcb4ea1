"""Every procedural material of the simulator exports clean: glTF-Validator (0 errors, 0 warnings)
on .gltf and .glb, pxr.UsdValidation on .usda and .usdz, MaterialX validation of the .mtlx."""

from __future__ import annotations

import pytest
from outputs_util import run_validator, usd_validation_errors

from svbrdf_tool.outputs import write_gltf, write_usd
from svbrdf_tool.outputs.materialx import validate_mtlx

materials = pytest.importorskip("svbrdf_tool.simulate.materials")
NAMES = materials.material_names()
RES = 48  # small: the writers' output does not depend on the resolution beyond the texture size


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("procedural")
    files = {}
    for name in NAMES:
        sv = materials.procedural_material(name, resolution=RES, seed=0)
        files[name] = {s: (write_gltf if s in (".gltf", ".glb") else write_usd)(sv, out / f"{name}{s}")
                       for s in (".gltf", ".glb", ".usda", ".usdz")}
    return files


def test_all_materials_are_glTF_validator_clean(node_tools, exported):
    paths = [f[s] for f in exported.values() for s in (".gltf", ".glb")]
    reports = run_validator(node_tools, *paths)
    bad = [(r["file"], r.get("fatal"), r.get("numErrors"), r.get("numWarnings")) for r in reports
           if r.get("fatal") or r["numErrors"] or r["numWarnings"]]
    assert len(reports) == 2 * len(NAMES) and bad == []


@pytest.mark.parametrize("name", NAMES)
def test_material_is_usd_and_materialx_clean(exported, name):
    for suffix in (".usda", ".usdz"):
        errors, _ = usd_validation_errors(exported[name][suffix])
        assert errors == [], (suffix, errors)
    ok, msg = validate_mtlx(exported[name][".usda"].with_suffix(".mtlx"))
    assert ok, msg
