"""Round trip: render a noise-free scan, ingest it, compare with texel-centre measurements.

Two renderers, same comparison:

1. **The simulator** (:func:`svbrdf_tool.simulate.simulate`, per camera pixel) writes a
   noise-free scan; the reference is :func:`svbrdf_tool.simulate.render_texel_measurements`
   of its ground-truth maps (the physics evaluated at the texel centres, no camera).
2. **A minimal forward render in this file**, independent of the simulator (only
   :mod:`svbrdf_tool.physics` shared): each camera pixel's ray
   (``Camera.unproject_rays``) meets z = 0 at ``x_p``, an analytic material is evaluated
   there, and the RGB measurement of pattern k is ``(rho_d,c D(x_p) + rho_s,c S(x_p)) . P_k``
   (unit-albedo lumitexels D, S; LED intensity 1), written as 16-bit TIFF frames.

Material choice: ingest bilinearly interpolates camera pixels at the projected texel
centres, and the simulator bilinearly interpolates the maps between texel centres.
A texture whose neighbouring texels differ strongly (the built-in fabric's weave,
leather's grain at their own texel size) then gives errors of several % that are the
camera's blur, not an ingest fault (measured: fabric at 16^2 has a ~10 % median error,
leather at 32^2 ~1 %).  The camera itself also samples coarsely: ~1.2 px/mm on
lightstage-mini here (0.6 px/mm at ``camera_scale`` 0.5), against 4.9 px/mm (x) /
3.1 px/mm (y) on lightstage-12288 for 5.12 texels/mm at 1024^2.  So the tests use a
*smooth* analytic material (parameters varying over tens of mm, roughness >= 0.15 so
the highlights of the 40 mm-pitch LEDs spread over many pixels) at 48^2, and the
smoothest built-in material (brushed metal) at a low texture resolution (16^2).

Tolerances (docs/scan-format.md section 7): median relative error <= 1 % over the masked texels; the 95th
percentile <= 5 % (bilinear interpolation of the measurement field, 16-bit
quantisation, and at the sample's edge taps that fall on pixels outside the sample,
which the simulator leaves black).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from svbrdf_tool.capture import from_device_units, ingest, load_scan
from svbrdf_tool.device import load_device
from svbrdf_tool.simulate import render_texel_measurements, simulate
from svbrdf_tool.svbrdf import SVBRDF
from svbrdf_tool.io.images import write_tiff16
from svbrdf_tool.patterns import save_patterns
from svbrdf_tool.physics import Rig, lumitexel_basis

pytestmark = pytest.mark.slow  # every test here shares a fixture of several seconds (README.md, 'Tests and benchmarks')

RES = 48
N_PATTERNS = 4
EXPOSURES_S = (1.0, 0.25)  # scaled below so the longer frame peaks at 0.8 of full scale
MEDIAN_RTOL = 0.01  # within 1 % (median)
P95_RTOL = 0.05  # bilinear interpolation of a smooth field + 16-bit quantisation
CHUNK = 4096  # pixels per forward-model chunk: 4096 x 768 LEDs x 3 float32 ~ 38 MB
CAMERA_SCALE = 0.5  # simulator tests: 128^2 camera (speed: ~4x fewer pixels to render)


def relative_errors(got, want):
    """(median, 95th percentile) of |got - want| / want, each the worst over patterns and channels."""
    assert np.all(want > 0)
    rel = (np.abs(got - want) / want).reshape(got.shape[0], -1)
    return float(np.median(rel, axis=0).max()), float(np.percentile(rel, 95, axis=0).max())


def smooth_material(pos_mm):
    """A smooth anisotropic material at world points (N, 3): parameters varying over tens of mm."""
    x, y = pos_mm[:, 0] / 100.0, pos_mm[:, 1] / 100.0  # in [-1, 1] over the sample
    rho_d = np.stack([0.45 + 0.2 * x, 0.35 + 0.15 * y, 0.25 + 0.1 * x * y], -1)
    rho_s = np.stack([0.8 + 0.3 * y, 0.9 - 0.2 * x, 1.0 + 0.1 * x], -1)
    tilt = 0.15 * np.stack([np.sin(1.5 * x), np.cos(1.2 * y) - 0.5, np.ones_like(x) / 0.15], -1)
    normal = tilt / np.linalg.norm(tilt, axis=-1, keepdims=True)
    angle = 0.6 * x + 0.3 * y
    tangent = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(x)], -1)
    ax = 0.25 + 0.08 * x
    ay = 0.18 + 0.05 * y
    return rho_d, rho_s, normal, tangent, ax, ay


def render_rgb(rig, patterns, pos_mm):
    """Noise-free RGB measurements (N, K, 3) in device units of the smooth material at ``pos_mm``."""
    out = np.zeros((pos_mm.shape[0], patterns.shape[0], 3), np.float32)
    P = patterns.astype(np.float32)
    for s in range(0, pos_mm.shape[0], CHUNK):
        p = pos_mm[s:s + CHUNK]
        rho_d, rho_s, n, t, ax, ay = smooth_material(p)
        f32 = lambda a: np.ascontiguousarray(a, np.float32)
        diffuse, specular = lumitexel_basis(rig, f32(p), f32(n), f32(t), f32(ax), f32(ay))
        bd, bs = diffuse @ P.T, specular @ P.T  # (n, K) unit-albedo measurements
        out[s:s + CHUNK] = bd[:, :, None] * rho_d[:, None, :] + bs[:, :, None] * rho_s[:, None, :]
    return out


@pytest.fixture(scope="module")
def rendered_scan(tmp_path_factory):
    dev = load_device("builtin:lightstage-mini")
    rig = Rig.from_device(dev)
    rng = np.random.default_rng(7)
    pats = np.round(rng.uniform(0, 1, (N_PATTERNS, dev.n_leds)) * 255) / 255
    root = tmp_path_factory.mktemp("roundtrip")
    (root / "frames").mkdir()
    sha = save_patterns(root / "patterns.npy", pats)
    pats = np.load(root / "patterns.npy")

    cam = dev.camera
    h, w = cam.height, cam.width
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = cam.unproject_rays(np.stack([u, v], -1)).reshape(-1, 3)
    c = cam.centre_mm
    t = -c[2] / rays[:, 2]
    hit = c + t[:, None] * rays
    # Render only the 2 x 2 pixels around each projected texel centre, the ones a bilinear lookup
    # reads (speed: ~9k of 65k pixels).  Everything else stays black, so an ingest that sampled
    # the wrong pixels would show large errors.
    pix, _ = cam.project(dev.texel_positions_mm(RES))
    near = np.zeros((h, w), bool)
    base = np.floor(pix).astype(int)
    for du in (0, 1):
        for dv in (0, 1):
            near[np.clip(base[:, 1] + dv, 0, h - 1), np.clip(base[:, 0] + du, 0, w - 1)] = True
    inside = near.ravel() & (t > 0)
    image = np.zeros((h * w, N_PATTERNS, 3), np.float32)
    image[inside] = render_rgb(rig, pats, hit[inside])
    image = image.reshape(h, w, N_PATTERNS, 3)
    peak = float(image.max())
    captures = []
    for k in range(N_PATTERNS):
        cam_rate = from_device_units(image[:, :, k], dev)  # camera values per second
        frames = []
        for i, e_rel in enumerate(EXPOSURES_S):
            e = e_rel * 0.8 / peak
            name = f"frames/p{k:02d}_e{i}.tif"
            write_tiff16(root / name, cam_rate * e)
            frames.append({"file": name, "exposure_s": e})
        captures.append({"pattern": k, "frames": frames})
    doc = {"format": "svbrdf-tool/scan", "version": 1, "device": "builtin:lightstage-mini",
           "device_fingerprint": dev.fingerprint, "patterns": {"file": "patterns.npy", "sha256": sha},
           "captures": captures, "meta": {"renderer": "tests/capture/test_roundtrip.py"}}
    (root / "scan.json").write_text(json.dumps(doc, indent=1))
    ref = render_rgb(rig, pats, dev.texel_positions_mm(RES))
    return root, ref


def test_roundtrip_own_renderer(rendered_scan):
    root, ref = rendered_scan
    m = ingest(root, resolution=RES, progress=False)
    assert m.mask.all() and not m.warnings  # lightstage-mini sees the whole sample; nothing saturates
    med, p95 = relative_errors(m.rgb[m.mask.ravel()], ref[m.mask.ravel()])
    assert med <= MEDIAN_RTOL, f"median relative error {med}"
    assert p95 <= P95_RTOL, f"95th percentile relative error {p95}"


def smooth_svbrdf(device, resolution):
    """:func:`smooth_material` sampled at the texel centres as an SVBRDF (maps for the simulator)."""
    rho_d, rho_s, n, t, ax, ay = smooth_material(device.texel_positions_mm(resolution))
    t = t - np.sum(t * n, -1, keepdims=True) * n
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    img = lambda a: np.asarray(a, np.float32).reshape(resolution, resolution, -1)
    return SVBRDF(diffuse_albedo=img(rho_d), specular_albedo=img(rho_s), normal=img(n), tangent=img(t),
                  roughness=img(np.stack([ax, ay], -1)), mask=np.ones((resolution, resolution), bool),
                  sample_size_mm=np.asarray(device.sample_size_mm, float))


def simulator_roundtrip(root, texels, fmt="tiff16", **material):
    simulate(root, device="builtin:lightstage-mini", n_patterns=N_PATTERNS, noise=False, fmt=fmt, seed=3,
             camera_scale=CAMERA_SCALE, workers=1, chunk=CHUNK, progress=False, **material)
    scan = load_scan(root)
    truth = SVBRDF.load(root / "gt")
    ref = render_texel_measurements(truth, scan.device, scan.patterns, chunk=CHUNK)
    m = ingest(root, resolution=texels, progress=False)
    assert m.device.fingerprint == scan.device.fingerprint  # the scaled camera travels as device.json
    assert m.mask.mean() > 0.95, m.warnings
    return relative_errors(m.rgb[m.mask.ravel()], ref[m.mask.ravel()])


@pytest.mark.parametrize("fmt", ["tiff16", pytest.param("exr", marks=pytest.mark.slow)])
def test_roundtrip_simulator_smooth_material(tmp_path, fmt):
    dev = load_device("builtin:lightstage-mini")
    med, p95 = simulator_roundtrip(tmp_path / "scan", RES, fmt=fmt, maps=smooth_svbrdf(dev, RES))
    assert med <= MEDIAN_RTOL, f"median relative error {med}"
    assert p95 <= P95_RTOL, f"95th percentile relative error {p95}"


@pytest.mark.slow
def test_roundtrip_simulator_procedural_material(tmp_path):
    """The built-in brushed metal at 16^2 texels (12.5 mm): measured median ~0.4 %, p95 ~2 %."""
    med, p95 = simulator_roundtrip(tmp_path / "scan", 16, material="brushed", resolution=16)
    assert med <= MEDIAN_RTOL, f"median relative error {med}"
    assert p95 <= P95_RTOL, f"95th percentile relative error {p95}"


@pytest.mark.slow
def test_noisy_scan_with_dark_frame(tmp_path):
    """The simulator's default sensor (shot + read noise, 3-frame auto brackets) plus a dark current and frame.

    Not a round trip to 1 %: the noise is real.  The long frames sit near 0.8 of full scale
    (16,000 e-: 0.8 % shot noise per pixel), so after the merge and the 4-pixel bilinear
    average the median |relative error| should be ~0.5 %; tolerance 2 %.  The dark
    subtraction must leave no bias: the median signed error within +-0.3 %.
    """
    dev = load_device("builtin:lightstage-mini")
    sv = smooth_svbrdf(dev, RES)
    root = tmp_path / "scan"
    simulate(root, maps=sv, device="builtin:lightstage-mini", n_patterns=N_PATTERNS, noise=True, dark=True, seed=5,
             camera_scale=CAMERA_SCALE, workers=1, chunk=CHUNK, progress=False)
    scan = load_scan(root)
    assert scan.dark is not None and all(len(c.frames) >= 3 for c in scan.captures)
    ref = render_texel_measurements(sv, scan.device, scan.patterns, chunk=CHUNK)
    m = ingest(root, resolution=RES, progress=False)
    valid = m.mask.ravel()
    rel = (m.rgb[valid] - ref[valid]) / ref[valid]
    assert np.median(np.abs(rel)) <= 0.02
    assert abs(np.median(rel)) <= 0.003
