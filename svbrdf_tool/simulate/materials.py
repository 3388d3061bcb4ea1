"""Built-in procedural materials: anisotropic GGX SVBRDFs of the kind a lightstage scans.

Each material is a function of the position on the sample (mm) and a seed, so it
can be generated at any texture resolution (default 1024) and gives the same
surface at every resolution (texel centres of docs/design.md section 2).  All six
parameter groups vary spatially, within the ranges of docs/design.md section 3:
``rho_d`` in [0, 1], ``rho_s`` in [0, 10], ``ax, ay`` in [0.006, 0.503]; normals
come from a height field (mm) by central differences of the height function,
tangents from the material's fibre / brushing direction orthogonalised against
the normal.  ``ax`` is the roughness along the tangent, ``ay`` along
``b = n x t``.

=========  ============================================================================
name       what it is
=========  ============================================================================
brushed    brushed aluminium plate with a spun (concentric) disc; tangent along the
           brushing (circumferential in the disc), ``ax`` << ``ay``: highlights
           stretch across the brushing; streaks, smudges, a few scratches
leather    pebble-grain leather (cellular grain, creases, mottled dye), nearly
           isotropic, rougher in the creases
fabric     2/2 twill denim: indigo warp along +y, ecru weft along +x; tangent along
           each thread (with yarn twist), ``ax`` (along) < ``ay`` (across) as for
           cylindrical fibres; thread bulges in the normals, slub dyeing
paper      printed paper: CMYK halftone (rotated screens) of a colour wheel, a
           gradient band and lines of text on a fibrous, cockled sheet; glossier,
           smoother ink; slight machine-direction anisotropy
wood       varnished flat-sawn wood: oblique growth rings (early/late wood), pores,
           a knot with the grain flowing around it (tangent), anisotropic sheen
           along the grain
=========  ============================================================================

Usage::

    svbrdf = procedural_material("brushed", resolution=1024, seed=0)

Unknown names raise :class:`~svbrdf_tool.errors.InputError` listing the valid ones.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..physics import ALPHA_MAX, ALPHA_MIN, RHO_D_MAX, RHO_S_MAX, orthogonal_tangent
from ..svbrdf import SVBRDF
from .noise import ValueNoise, Worley, fbm, noise_key, smoothstep

MAX_RESOLUTION = 8192


@dataclass(frozen=True)
class Surface:
    """The texel grid a material is evaluated on.

    Attributes
    ----------
    X, Y : (R, R) float64
        Texel-centre coordinates, mm (row 0 at +y, column 0 at -x).
    texel_mm : float
        Texel pitch, mm (the larger of the two axes).
    seed : int
    name : str
        Material name (seeds the noise layers together with ``seed``).
    """

    X: np.ndarray
    Y: np.ndarray
    texel_mm: float
    seed: int
    name: str

    def key(self, layer: int) -> int:
        """The noise key of layer ``layer`` (independent layers)."""
        return noise_key(self.seed, self.name, layer)

    def rng(self, layer: int) -> np.random.Generator:
        """A generator for the few discrete random choices of layer ``layer``."""
        return np.random.default_rng(self.key(layer))


def texel_grid(resolution: int, sample_size_mm=(200.0, 200.0)):
    """(X, Y) texel centres, each (R, R) mm: ``x = -W/2 + (j + 0.5) W/R``, ``y = H/2 - (i + 0.5) H/R``."""
    W, H = (float(v) for v in sample_size_mm)
    x = -W / 2 + (np.arange(resolution) + 0.5) * (W / resolution)
    y = H / 2 - (np.arange(resolution) + 0.5) * (H / resolution)
    return np.meshgrid(x, y)


def normal_from_height(height, X, Y, eps_mm: float, max_tilt_deg: float = 45.0) -> np.ndarray:
    """Unit normals (R, R, 3) of the surface ``z = height(x, y)`` (mm), by central differences.

    The tilt from +z is limited to ``max_tilt_deg`` (the camera looks at 45 degrees).
    """
    e = float(eps_mm)
    hx = (height(X + e, Y) - height(X - e, Y)) / (2 * e)
    hy = (height(X, Y + e) - height(X, Y - e)) / (2 * e)
    slope = np.hypot(hx, hy)
    limit = np.tan(np.radians(max_tilt_deg))
    k = np.where(slope > limit, limit / np.maximum(slope, 1e-12), 1.0)
    n = np.stack([-hx * k, -hy * k, np.ones_like(hx)], -1)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def _dirs(angle):
    return np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], -1)


def _rgb(*channels):
    return np.stack(np.broadcast_arrays(*channels), -1)


# ------------------------------------------------------------------ brushed metal
def _brushed(s: Surface) -> dict:
    X, Y = s.X, s.Y
    disc_c, disc_r = (38.0, -28.0), 46.0
    wave = ValueNoise(s.key(1), 70.0)
    streak_n = ValueNoise(s.key(2), (30.0, 0.3))
    fine_n = ValueNoise(s.key(3), (7.0, 0.11))
    dents_key = s.key(4)
    rng = s.rng(5)
    n_scr = 7
    scr_c = rng.uniform(-85, 85, (n_scr, 2))
    scr_a = np.pi / 2 + rng.uniform(-0.7, 0.7, n_scr)  # mostly across the brushing
    scr_l = rng.uniform(15, 70, n_scr)

    def frame(x, y):
        dx, dy = x - disc_c[0], y - disc_c[1]
        r = np.hypot(dx, dy)
        disc = r < disc_r
        theta = np.radians(4.0) * wave(x, y)  # the plate's brushing, waving about +x
        s_lin = x * np.cos(theta) + y * np.sin(theta)
        w_lin = -x * np.sin(theta) + y * np.cos(theta)
        s_c = np.where(disc, r * np.arctan2(dy, dx), s_lin)  # along the brushing
        w_c = np.where(disc, r, w_lin)  # across it
        return s_c, w_c, disc, theta, dx, dy, r

    def scratches(x, y):
        depth = np.zeros(np.shape(x), np.float32)
        for (cx, cy), a, ln in zip(scr_c, scr_a, scr_l):
            ux, uy = np.cos(a), np.sin(a)
            hx, hy = abs(ux) * ln / 2 + 1.0, abs(uy) * ln / 2 + 1.0  # bounding box (+1 mm: exp(-31) beyond)
            near = np.nonzero((np.abs(x - cx) < hx) & (np.abs(y - cy) < hy))
            px, py = x[near] - cx, y[near] - cy
            along = np.clip(px * ux + py * uy, -ln / 2, ln / 2)
            d = np.hypot(px - along * ux, py - along * uy)
            depth[near] = np.maximum(depth[near], np.exp(-(d / 0.18) ** 2))
        return depth

    def height(x, y):
        s_c, w_c, disc, *_ , r = frame(x, y)
        dents = 0.25 * fbm(dents_key, x, y, 30.0, 3)
        groove = -0.04 * np.exp(-(((r - disc_r) / 0.5) ** 2))
        return dents + 0.0015 * streak_n(s_c, w_c) + groove - 0.008 * scratches(x, y)

    s_c, w_c, disc, theta, dx, dy, r = frame(X, Y)
    streak = streak_n(s_c, w_c)
    fine = fine_n(s_c, w_c)
    smudge = np.clip(fbm(s.key(6), X, Y, 22.0, 3) * 1.8 - 0.55, 0, 1)
    scr = scratches(X, Y)
    tangent = np.where(disc[..., None], np.stack([-dy, dx, 0 * dx], -1) / np.maximum(r, 1e-6)[..., None], _dirs(theta))

    ax = np.where(disc, 0.06, 0.045) * np.exp(0.35 * streak + 0.25 * fine) * (1 + 0.6 * smudge)
    ay = np.where(disc, 0.22, 0.32) * np.exp(0.15 * streak + 0.1 * fine) * (1 + 0.2 * smudge)
    ax = ax + (0.3 - ax) * scr  # scratches: rough and isotropic
    ay = ay + (0.3 - ay) * scr
    metal = 7.5 * (1 + 0.06 * streak + 0.05 * fbm(s.key(7), X, Y, 12.0, 3)) * (1 - 0.25 * smudge) * (1 - 0.35 * scr)
    rho_s = _rgb(metal * 1.0, metal * 1.01, metal * 1.04)
    dust = 0.03 * (1 + 0.5 * fbm(s.key(8), X, Y, 9.0, 3)) + 0.03 * smudge
    rho_d = _rgb(dust, dust, dust * 1.05)
    return dict(rho_d=rho_d, rho_s=rho_s, normal=normal_from_height(height, X, Y, 0.05), tangent=tangent, ax=ax, ay=ay)


# ----------------------------------------------------------------------- leather
def _leather(s: Surface) -> dict:
    X, Y = s.X, s.Y
    grain = Worley(s.key(1), 1.3)
    relief_key = s.key(2)

    def height(x, y):
        f1, f2 = grain(x, y)
        return 0.05 * smoothstep(0.0, 0.4, f2 - f1) + 0.25 * fbm(relief_key, x, y, 14.0, 3)

    f1, f2 = grain(X, Y)
    crease = 1 - smoothstep(0.0, 0.18, f2 - f1)
    mottle = fbm(s.key(3), X, Y, 18.0, 4)
    hue = fbm(s.key(4), X, Y, 30.0, 3)
    base = 1 + 0.22 * mottle
    shade = 1 - 0.45 * crease
    rho_d = _rgb(0.32 * base * (1 + 0.08 * hue), 0.16 * base, 0.075 * base * (1 - 0.08 * hue)) * shade[..., None]
    wear = smoothstep(0.25, 0.6, fbm(s.key(5), X, Y, 25.0, 3))  # polished, worn areas
    spec = 0.25 * (1 + 0.3 * fbm(s.key(6), X, Y, 6.0, 3)) * (1 - 0.7 * crease) * (1 + 0.6 * wear)
    rho_s = _rgb(spec, spec * 0.98, spec * 0.96)
    a = 0.22 * np.exp(0.25 * fbm(s.key(7), X, Y, 5.0, 3)) * (1 + 0.8 * crease) * (1 - 0.35 * wear)
    aniso = 0.12 * fbm(s.key(8), X, Y, 20.0, 2)
    angle = np.pi * fbm(s.key(9), X, Y, 40.0, 2)
    return dict(rho_d=rho_d, rho_s=rho_s, normal=normal_from_height(height, X, Y, 0.04), tangent=_dirs(angle),
                ax=a * (1 + aniso), ay=a * (1 - aniso))


# ------------------------------------------------------------------------ fabric
def _fabric(s: Surface) -> dict:
    X, Y = s.X, s.Y
    pitch = 0.9  # mm per thread
    offset = 300.0 * pitch  # keep cell indices positive over the sample
    slub_warp = ValueNoise(s.key(1), (pitch, 5.0))
    slub_weft = ValueNoise(s.key(2), (5.0, pitch))
    twist = np.radians(15.0)

    def weave(x, y):
        gx, gy = (x + offset) / pitch, (y + offset) / pitch
        cx, cy = np.floor(gx), np.floor(gy)
        fx, fy = gx - cx, gy - cy
        warp_top = ((cx + cy) % 4) < 2  # 2/2 twill: diagonal ribs
        # centre lines of the threads (constant across a thread, varying along it)
        xc = (cx + 0.5) * pitch - offset
        yc = (cy + 0.5) * pitch - offset
        return warp_top, fx, fy, xc, yc

    def height(x, y):
        warp_top, fx, fy, xc, yc = weave(x, y)
        across = np.where(warp_top, fx, fy)
        along = np.where(warp_top, fy, fx)
        slub = np.where(warp_top, slub_warp(xc, y), slub_weft(x, yc))
        # a float bulges across (cylinder-like) and tapers to 0 at its ends, so the height is continuous
        return 0.12 * (1 + 0.2 * slub) * np.sin(np.pi * across) * np.sqrt(np.sin(np.pi * along))

    warp_top, fx, fy, xc, yc = weave(X, Y)
    across = np.where(warp_top, fx, fy)
    sw, sf = slub_warp(xc, Y), slub_weft(X, yc)
    wash = 0.5 * np.clip(fbm(s.key(3), X, Y, 30.0, 3) * 1.2 + 0.2, 0, 1)  # stone-wash fading of the indigo
    indigo = np.array([0.045, 0.07, 0.18]) * (1 + 0.35 * sw)[..., None]
    indigo = indigo + (np.array([0.25, 0.33, 0.50]) - indigo) * wash[..., None]
    ecru = np.array([0.62, 0.58, 0.50]) * (1 + 0.08 * sf)[..., None]
    gap = 1 - 0.4 * smoothstep(0.38, 0.5, np.abs(across - 0.5))  # shadowed thread edges
    rho_d = np.where(warp_top[..., None], indigo, ecru) * gap[..., None]
    fuzz = fbm(s.key(4), X, Y, 2.0, 3)
    spec = np.where(warp_top, 0.35, 0.25) * (1 + 0.2 * fuzz)
    rho_s = _rgb(spec, spec, spec)
    angle = np.where(warp_top, np.pi / 2 + twist, -twist)  # warp along +y, weft along +x, yarn twist
    ax = 0.12 * np.exp(0.2 * fuzz)  # along the fibres
    ay = 0.42 * np.exp(0.1 * fuzz)  # across them
    return dict(rho_d=rho_d, rho_s=rho_s, normal=normal_from_height(height, X, Y, 0.03), tangent=_dirs(angle),
                ax=ax, ay=ay)


# ------------------------------------------------------------------------- paper
def _hsv_to_rgb(h, s, v):
    k = lambda n: (n + h * 6) % 6
    f = lambda n: v - v * s * np.clip(np.minimum(k(n), 4 - k(n)), 0, 1)
    return _rgb(f(5), f(3), f(1))


def _print_image(s: Surface) -> np.ndarray:
    """The continuous-tone picture that is printed: (R, R, 3) in [0, 1]."""
    X, Y = s.X, s.Y
    img = np.ones(X.shape + (3,))
    # a colour wheel
    dx, dy = X + 40, Y - 30
    r = np.hypot(dx, dy)
    wheel = _hsv_to_rgb(np.arctan2(dy, dx) / (2 * np.pi) % 1.0, np.clip(r / 45, 0, 1), 1.0)
    img = np.where((r < 45)[..., None], wheel, img)
    # a gradient band, cyan -> magenta -> yellow
    band = (Y > -88) & (Y < -48) & (np.abs(X) < 88)
    t = np.clip((X + 88) / 176, 0, 1)
    grad = np.where((t < 0.5)[..., None],
                    _rgb(2 * t, 1 - 2 * t, np.ones_like(t)),
                    _rgb(np.ones_like(t), 2 * t - 1, 2 - 2 * t))
    img = np.where(band[..., None], grad, img)
    # lines of "text": words of random length
    rng = s.rng(1)
    line = np.floor((80 - Y) / 4.5)
    in_lines = (X > 18) & (X < 90) & (Y < 80) & (Y > 5)
    glyph = ((80 - Y) % 4.5) < 2.2
    words = rng.uniform(0, 1, 512)
    word_id = np.clip(np.floor((X - 18) / 6.0) + 13 * line, 0, 511).astype(int)
    word_pos = ((X - 18) % 6.0) / 6.0
    ink = in_lines & glyph & (word_pos < 0.3 + 0.6 * words[word_id]) & (((X * 3.1) % 1.0) < 0.75)
    img = np.where(ink[..., None], 0.0, img)
    frame = ((np.abs(X) > 93) & (np.abs(X) < 94.2) & (np.abs(Y) < 94.2)) | (
        (np.abs(Y) > 93) & (np.abs(Y) < 94.2) & (np.abs(X) < 94.2))
    return np.where(frame[..., None], 0.0, img)


def _paper(s: Surface) -> dict:
    X, Y = s.X, s.Y
    img = _print_image(s)
    k = 1 - img.max(-1)
    cmy = (1 - img - k[..., None]) / np.maximum(1 - k, 1e-6)[..., None]
    coverage = {"C": cmy[..., 0], "M": cmy[..., 1], "Y": cmy[..., 2], "K": k}
    screens = {"C": 15.0, "M": 75.0, "Y": 0.0, "K": 45.0}
    transmit = {"C": (0.15, 0.62, 0.90), "M": (0.90, 0.20, 0.55), "Y": (0.97, 0.90, 0.15), "K": (0.08, 0.08, 0.09)}
    cell = 0.7  # mm, halftone screen ruling
    width = np.clip(0.8 * s.texel_mm / cell, 0.02, 1.5)  # anti-aliasing of the dot edges
    paper = np.array([0.84, 0.83, 0.79]) * (1 + 0.03 * fbm(s.key(2), X, Y, 1.5, 4))[..., None]
    rho_d = paper
    total = np.zeros(X.shape)
    for name, angle in screens.items():
        a = np.radians(angle)
        u = (X * np.cos(a) + Y * np.sin(a)) / cell
        v = (-X * np.sin(a) + Y * np.cos(a)) / cell
        spot = 0.5 * (np.cos(2 * np.pi * u) + np.cos(2 * np.pi * v))
        tau = np.cos(np.pi * np.clip(coverage[name], 0, 1))
        ink = np.where(coverage[name] > 1e-3, smoothstep(tau - width, tau + width, spot), 0.0)
        ink = np.where(coverage[name] > 0.999, 1.0, ink)
        rho_d = rho_d * (1 - ink[..., None] * (1 - np.array(transmit[name])))
        total += ink
    inked = np.clip(total, 0, 1)
    spec = 0.06 * (1 + 0.2 * fbm(s.key(3), X, Y, 1.0, 3)) + 0.35 * inked
    rho_s = _rgb(spec, spec, spec)
    a_paper = 0.38 * np.exp(0.15 * fbm(s.key(4), X, Y, 0.8, 3))
    a = a_paper + (0.16 - a_paper) * inked
    aniso = 1.15 + (1.0 - 1.15) * inked  # fibres along the machine direction (+x)
    angle = np.radians(3.0) * fbm(s.key(5), X, Y, 20.0, 2)
    fibre_key, cockle_key = s.key(6), s.key(7)

    def height(x, y):
        return (0.004 * fbm(fibre_key, x, y, 0.5, 3)
                + 0.35 * fbm(cockle_key, x, y, 35.0, 2))

    return dict(rho_d=rho_d, rho_s=rho_s, normal=normal_from_height(height, X, Y, 0.03), tangent=_dirs(angle),
                ax=a * aniso, ay=a / aniso)


# -------------------------------------------------------------------------- wood
def _wood(s: Surface) -> dict:
    X, Y = s.X, s.Y
    knot_c, knot_r = np.array([-55.0, 45.0]), 7.0
    warp_key = s.key(1)
    centre_n = ValueNoise(s.key(2), 80.0)
    grain_n = ValueNoise(s.key(3), (15.0, 0.25))
    pore_n = ValueNoise(s.key(4), (3.0, 0.2))

    def rings(x, y):
        """Growth-ring coordinate (rings of 2.6 mm) of an oblique flat-sawn cut, and the knot distance."""
        y0 = 12.0 + 10.0 * centre_n(x, 0 * x)
        z0 = 18.0 + 0.06 * x  # depth of the pith below the cut, mm
        d = np.sqrt((y - y0) ** 2 + z0 ** 2)
        d = d + 1.2 * fbm(warp_key, x, y, (40.0, 10.0), 3)
        kr = np.hypot(x - knot_c[0], y - knot_c[1])
        d = d + 14.0 * np.exp(-(kr ** 2) / (2 * 9.0 ** 2))
        return d / 2.6, kr

    def height(x, y):
        r, kr = rings(x, y)
        f = r % 1.0
        late = smoothstep(0.62, 0.82, f) * (1 - smoothstep(0.93, 1.0, f))
        pore = smoothstep(0.55, 0.8, pore_n(x, y))
        return 0.008 * late - 0.01 * pore * (1 - late)

    r, kr = rings(X, Y)
    f = r % 1.0
    late = smoothstep(0.62, 0.82, f) * (1 - smoothstep(0.93, 1.0, f))
    knot = 1 - smoothstep(knot_r - 0.8, knot_r + 0.8, kr)
    knot_rings = 0.5 + 0.5 * np.cos(2 * np.pi * kr / 0.8)
    late = late + (0.6 + 0.4 * knot_rings - late) * knot
    streak = grain_n(X, Y)
    pore = smoothstep(0.55, 0.8, pore_n(X, Y)) * (1 - late) * (1 - knot)
    early_c, late_c = np.array([0.58, 0.38, 0.21]), np.array([0.33, 0.19, 0.09])
    col = early_c + (late_c - early_c) * late[..., None]
    rho_d = col * ((1 + 0.10 * streak) * (1 - 0.35 * pore) * (1 - 0.35 * knot))[..., None]
    spec = 0.9 * (1 + 0.1 * fbm(s.key(5), X, Y, 10.0, 3)) * (1 - 0.35 * pore)
    rho_s = _rgb(spec, spec, spec)
    ay = 0.07 * np.exp(0.2 * fbm(s.key(6), X, Y, 8.0, 3)) * (1 + 1.5 * pore) * (1 + 1.0 * knot)
    ax = ay * (1.7 - 0.7 * knot)  # sheen along the grain; isotropic end grain in the knot
    # fibres: along the log (+x), flowing around the knot as potential flow around a cylinder
    px, py = X - knot_c[0], Y - knot_c[1]
    rr = np.maximum(px * px + py * py, (0.5 * knot_r) ** 2)
    a2 = knot_r ** 2
    vx = 1 - a2 * (px * px - py * py) / rr ** 2
    vy = -2 * a2 * px * py / rr ** 2
    wave = np.radians(3.0) * ValueNoise(s.key(7), 25.0)(X, Y)
    angle = np.arctan2(vy, vx) + wave
    return dict(rho_d=rho_d, rho_s=rho_s, normal=normal_from_height(height, X, Y, 0.03), tangent=_dirs(angle),
                ax=ax, ay=ay)


#: name -> generator (Surface -> parameter dict).  Valid names for ``--material``.
MATERIALS = {
    "brushed": _brushed,
    "leather": _leather,
    "fabric": _fabric,
    "paper": _paper,
    "wood": _wood,
}
#: Longer spellings accepted for the same materials.
ALIASES = {"brushed-metal": "brushed", "woven-fabric": "fabric", "printed-paper": "paper", "denim": "fabric"}


def material_names() -> list[str]:
    """The valid built-in material names."""
    return sorted(MATERIALS)


def resolve_material_name(name: str) -> str:
    """The canonical material name, or :class:`InputError` listing the valid names."""
    key = str(name).strip().lower()
    key = ALIASES.get(key, key)
    if key not in MATERIALS:
        close = difflib.get_close_matches(key, list(MATERIALS) + list(ALIASES), n=1)
        hint = f" (did you mean '{ALIASES.get(close[0], close[0])}'?)" if close else ""
        raise InputError(f"unknown material '{name}'{hint}; valid materials: {', '.join(material_names())}")
    return key


def procedural_material(name: str, resolution: int = 1024, seed: int = 0, sample_size_mm=(200.0, 200.0)) -> SVBRDF:
    """Generate built-in material ``name`` as an :class:`SVBRDF` of ``resolution`` x ``resolution`` texels.

    Parameters
    ----------
    name : str
        One of :func:`material_names` (or an alias: brushed-metal, woven-fabric, printed-paper, denim).
    resolution : int
        Texels per side, 1 .. 8192 (default 1024).
    seed : int
        Deterministic: the same (name, seed) is the same surface at every resolution.
    sample_size_mm : (W, H)
        Physical size of the sample, mm (the device's ``sample.size_mm``).

    Returns
    -------
    SVBRDF with every parameter inside the ranges of docs/design.md section 3, all texels valid.
    """
    key = resolve_material_name(name)
    resolution = int(resolution)
    if resolution < 1 or resolution > MAX_RESOLUTION:
        raise InputError(f"texture resolution {resolution} is outside 1..{MAX_RESOLUTION}")
    X, Y = texel_grid(resolution, sample_size_mm)
    texel = max(float(sample_size_mm[0]), float(sample_size_mm[1])) / resolution
    p = MATERIALS[key](Surface(X=X, Y=Y, texel_mm=texel, seed=int(seed), name=key))
    normal = p["normal"].astype(np.float32)
    tangent = orthogonal_tangent(np.asarray(p["tangent"], np.float32), normal).astype(np.float32)
    rough = np.stack([np.broadcast_to(p["ax"], X.shape), np.broadcast_to(p["ay"], X.shape)], -1)
    return SVBRDF(
        diffuse_albedo=np.clip(p["rho_d"], 0.0, RHO_D_MAX).astype(np.float32),
        specular_albedo=np.clip(p["rho_s"], 0.0, RHO_S_MAX).astype(np.float32),
        normal=normal,
        tangent=tangent,
        roughness=np.clip(rough, ALPHA_MIN, ALPHA_MAX).astype(np.float32),
        mask=np.ones(X.shape, bool),
        sample_size_mm=np.asarray(sample_size_mm, float),
        meta={"source": "procedural", "material": key, "seed": int(seed)},
    )
