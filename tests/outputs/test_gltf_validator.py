"""The Khronos glTF-Validator (npm gltf-validator, run with Node) on what we write.

0 errors and 0 warnings on .gltf and .glb, for each test material; and the validator does
catch a broken file (so a clean report means something).
"""

from __future__ import annotations

import json

from outputs_samples import brushed_metal, isotropic_plastic, spun_metal
from outputs_util import run_validator

from svbrdf_tool.outputs import write_gltf

MATERIALS = {
    "brushed": lambda: brushed_metal(32),
    "brushed_masked": lambda: brushed_metal(32, mask_border=3, size_mm=(120.0, 80.0)),
    "spun": lambda: spun_metal(32),
    "isotropic": lambda: isotropic_plastic(16),
}


def _summary(report):
    return [(m["code"], m["severity"], m.get("pointer"), m["message"]) for m in report.get("messages", [])
            if m["severity"] <= 1]  # 0 error, 1 warning


def test_validator_reports_zero_errors_and_warnings(node_tools, tmp_path):
    files = []
    for name, make in MATERIALS.items():
        sv = make()
        files += [write_gltf(sv, tmp_path / f"{name}.gltf"), write_gltf(sv, tmp_path / f"{name}.glb")]
    reports = run_validator(node_tools, *files)
    assert len(reports) == len(files)
    for r in reports:
        assert "fatal" not in r, r
        assert (r["numErrors"], r["numWarnings"]) == (0, 0), (r["file"], _summary(r))
        # the validator really read the images (external and embedded) and the extensions
        images = [res for res in r["info"]["resources"] if res["pointer"].startswith("/images/")]
        assert all("image" in res for res in images), images
        bits = sorted(res["image"]["bits"] for res in images)
        if "isotropic" in str(r["file"]):  # no anisotropy texture, no extension
            assert bits == [8, 8, 16, 16]
            assert r["info"]["extensionsUsed"] == ["KHR_materials_specular"]
        else:
            assert bits == [8, 8, 16, 16, 16]
            assert set(r["info"]["extensionsUsed"]) == {"KHR_materials_anisotropy", "KHR_materials_specular"}


def test_validator_catches_broken_files(node_tools, tmp_path):
    good = write_gltf(brushed_metal(16), tmp_path / "good.gltf")
    doc = json.loads(good.read_text())
    # 1. a NORMAL accessor reaching past the end of its bufferView
    bad = json.loads(json.dumps(doc))
    prim = bad["meshes"][0]["primitives"][0]
    bad["accessors"][prim["attributes"]["NORMAL"]]["byteOffset"] = 4096
    (tmp_path / "bad_accessor.gltf").write_text(json.dumps(bad))
    # 2. an anisotropy strength out of range and a missing texture index
    bad2 = json.loads(json.dumps(doc))
    ext = bad2["materials"][0]["extensions"]["KHR_materials_anisotropy"]
    ext["anisotropyStrength"] = 2.0
    ext["anisotropyTexture"]["index"] = 17
    (tmp_path / "bad_material.gltf").write_text(json.dumps(bad2))
    # 3. a truncated GLB
    glb = write_gltf(brushed_metal(16), tmp_path / "good.glb").read_bytes()
    (tmp_path / "truncated.glb").write_bytes(glb[: len(glb) // 2])
    reports = {r["file"].split("/")[-1]: r for r in run_validator(
        node_tools, tmp_path / "bad_accessor.gltf", tmp_path / "bad_material.gltf", tmp_path / "truncated.glb")}
    codes = lambda r: {m["code"] for m in r["messages"] if m["severity"] == 0}
    assert reports["bad_accessor.gltf"]["numErrors"] > 0
    assert "ACCESSOR_TOO_LONG" in codes(reports["bad_accessor.gltf"]), codes(reports["bad_accessor.gltf"])
    r2 = reports["bad_material.gltf"]
    assert r2["numErrors"] >= 2
    assert "VALUE_NOT_IN_RANGE" in codes(r2) and "UNRESOLVED_REFERENCE" in codes(r2)
    r3 = reports["truncated.glb"]
    assert r3.get("fatal") or r3["numErrors"] > 0


def test_validator_reads_external_images(node_tools, tmp_path):
    good = write_gltf(brushed_metal(16), tmp_path / "m.gltf")
    (tmp_path / "m_anisotropy.png").write_bytes(b"not a png at all")
    (r,) = run_validator(node_tools, good)
    assert ("IMAGE_UNRECOGNIZED_FORMAT", "/images/3") in {(m["code"], m["pointer"]) for m in r["messages"]}
    assert r["numErrors"] + r["numWarnings"] > 0
