"""The texture set shared by the glTF and USD writers, and its exact inverse.

An :class:`~svbrdf_tool.svbrdf.SVBRDF` (docs/design.md section 4) is encoded into the
glTF 2.0 metallic-roughness model with ``KHR_materials_anisotropy`` and
``KHR_materials_specular`` (see ``docs/materials.md`` for what is and is not
preserved).  Per texel, with ``a_min = min(ax, ay)`` and ``a_max = max(ax, ay)``:

    roughness r  = sqrt(a_min)                              (metallicRoughness G)
    strength  s  = sqrt((a_max - a_min) / (1 - a_min))      (anisotropy B)
    direction d  = the axis of a_max, in the quad's tangent plane (anisotropy RG)

so that glTF's ``alpha_t = mix(r^2, 1, s^2) = a_max`` along ``d`` and
``alpha_b = r^2 = a_min`` across it (KHR_materials_anisotropy).  The OpenPBR MaterialX
document (:func:`.materialx.openpbr_network`) reads two more textures:

    specular_roughness             r_o = ((a_max^2 + a_min^2) / 2)^(1/4)   (openpbr_roughness R)
    specular_roughness_anisotropy  a_o = 1 - a_min / a_max                 (openpbr_roughness G)
    geometry_tangent               the axis of a_max, 3-D, tangent space    (openpbr_tangent RGB)

so that OpenPBR's ``alpha_x = r_o^2 sqrt(2 / (1 + (1 - a_o)^2)) = a_max`` along the
tangent and ``alpha_y = (1 - a_o) alpha_x = a_min`` across it.

Frames.  The quad's tangent frame is the flat sample's ``(t0, b0, n0) = (+x, +y,
+z)`` of the device frame (docs/design.md section 2), so the maps' world-frame vectors
*are* tangent-space vectors: ``x`` along +u (texture columns), ``y`` towards
texture row 0 (glTF's +Y-up normal-map convention), ``z`` along the normal.

Quantisation.  Data textures are 16-bit linear (value ``q / 65535``); colour
textures (base colour, specular colour) are 8-bit sRGB, as glTF requires for
``baseColorTexture`` and ``specularColorTexture``.

Texture row 0 is texel row 0 (+y) and glTF uv (0, 0) is the image's top-left, so
images are written without any flip; USD's ``st`` flips ``t`` instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import InputError
from ..io.images import srgb_encode
from ..physics.frames import orthogonal_tangent

Q16 = 65535  # 16-bit PNG code range
Q8 = 255  # 8-bit PNG code range
UNIT_TOL = 1e-2  # |v| may differ from 1 by this much (EXR float32 maps, fitting output); renormalised
ALPHA_LIMIT = 1.0  # glTF's alpha_t = mix(r^2, 1, s^2) cannot exceed 1
RHO_TOL = 0.05  # albedos up to this far outside [0, 1] (rho_d) / below 0 (rho_s) are clipped and
#                 counted (fitting noise); further out is an error (wrong units, not albedo)
MIN_NORMAL_Z = 1e-3  # a normal must point out of the sample (n.z > 0); glTF cannot show others


@dataclass
class MaterialTextures:
    """Quantised textures of one material, ready to be written as PNG files.

    All images are (R, R, C) with row 0 = texel row 0 (+y, the top of the image).

    Attributes
    ----------
    base_color : (R, R, 3|4) uint8  sRGB-encoded rho_d; 4 channels (alpha = mask) when some
        texels are masked out.
    metallic_roughness : (R, R, 3) uint16  linear; R = 1 (unused), G = roughness r (``sqrt(a_min)``,
        or ``(ax ay)^(1/4)`` when the anisotropy is dropped), B = metallic 0.
    normal : (R, R, 3) uint16  linear; tangent-space unit normal n mapped by ``n * 0.5 + 0.5``.
    anisotropy : (R, R, 3) uint16  linear; RG = direction of the larger alpha in [-1, 1]
        mapped by ``d * 0.5 + 0.5``, B = strength s in [0, 1].
    specular_color : (R, R, 3) uint8  sRGB-encoded ``rho_s / specular_color_factor``.
    specular_color_factor : (3,) float  per-channel maximum of rho_s (0 where a channel is all 0).
    preview_roughness : (R, R) uint16  linear isotropic roughness ``(ax ay)^(1/4)`` (alpha = the
        geometric mean of ax and ay) for models without anisotropy (UsdPreviewSurface).
    openpbr_roughness : (R, R, 3) uint16  linear; R = OpenPBR ``specular_roughness``, G =
        ``specular_roughness_anisotropy`` (:func:`openpbr_from_alphas`), B = 0.
    openpbr_tangent : (R, R, 3) uint16  linear; the unit axis of the larger alpha (3-D, perpendicular
        to n, the stored tangent's or bitangent's sign) mapped by ``d * 0.5 + 0.5``.
    masked : bool  whether ``base_color`` carries an alpha mask.
    anisotropic : bool  whether the writers carry the anisotropy (see ``encode_textures``'s
        ``anisotropy`` mode); when False they leave it out and glTF viewers use the isotropic
        lobe, which follows the normal map (docs/materials.md).
    """

    base_color: np.ndarray
    metallic_roughness: np.ndarray
    normal: np.ndarray
    anisotropy: np.ndarray
    specular_color: np.ndarray
    specular_color_factor: np.ndarray
    preview_roughness: np.ndarray
    masked: bool
    anisotropic: bool = True
    stats: dict = field(default_factory=dict)
    openpbr_roughness: np.ndarray | None = None
    openpbr_tangent: np.ndarray | None = None


# ---------------------------------------------------------------- scalar maps
def anisotropy_from_alphas(ax, ay):
    """glTF ``(roughness, strength, x_is_larger)`` from GGX alphas (any shape).

    ``roughness = sqrt(a_min)``, ``strength = sqrt((a_max - a_min) / (1 - a_min))``, both in
    [0, 1] for alphas in (0, 1]; ``x_is_larger`` is True where ``ax >= ay`` (the anisotropy
    direction is then the tangent, else the bitangent).

    >>> r, s, x = anisotropy_from_alphas(0.04, 0.25)  # s^2 = (0.25 - 0.04) / (1 - 0.04) = 0.21875
    >>> round(float(r), 6), round(float(s), 6), round(float(s * s), 6), bool(x)
    (0.2, 0.467707, 0.21875, False)
    """
    ax = np.asarray(ax, np.float64)
    ay = np.asarray(ay, np.float64)
    a_min = np.minimum(ax, ay)
    a_max = np.maximum(ax, ay)
    roughness = np.sqrt(a_min)
    strength = np.sqrt(np.clip((a_max - a_min) / np.maximum(1.0 - a_min, 1e-12), 0.0, 1.0))
    return roughness, strength, ax >= ay


def alphas_from_anisotropy(roughness, strength):
    """Inverse of :func:`anisotropy_from_alphas`: ``(a_min, a_max)`` (glTF's alpha_b, alpha_t).

    KHR_materials_anisotropy's ``alpha_t = mix(r^2, 1, s^2)``, ``alpha_b = r^2``:

    >>> [round(float(a), 6) for a in alphas_from_anisotropy(0.2, np.sqrt(0.21875))]
    [0.04, 0.25]
    """
    r2 = np.asarray(roughness, np.float64) ** 2
    s2 = np.asarray(strength, np.float64) ** 2
    return r2, r2 * (1.0 - s2) + s2


def openpbr_from_alphas(ax, ay):
    """OpenPBR ``(specular_roughness, specular_roughness_anisotropy)`` from GGX alphas (any shape).

    The inverse of MaterialX's ``open_pbr_anisotropy`` (``alpha_x = r^2 sqrt(2 / (1 + (1 - a)^2))``,
    ``alpha_y = (1 - a) alpha_x``) with ``alpha_x = a_max`` along the tangent:
    ``r = ((a_max^2 + a_min^2) / 2)^(1/4)``, ``a = 1 - a_min / a_max``.

    >>> r, a = openpbr_from_alphas(0.04, 0.25)
    >>> round(float(r), 6), round(float(a), 6)
    (0.423114, 0.84)
    """
    ax = np.asarray(ax, np.float64)
    ay = np.asarray(ay, np.float64)
    a_min = np.minimum(ax, ay)
    a_max = np.maximum(ax, ay)
    return ((a_max ** 2 + a_min ** 2) / 2.0) ** 0.25, 1.0 - a_min / a_max


def alphas_from_openpbr(roughness, anisotropy):
    """Inverse of :func:`openpbr_from_alphas`, as ``open_pbr_anisotropy`` computes it: ``(a_min, a_max)``.

    >>> [round(float(a), 9) for a in alphas_from_openpbr(*openpbr_from_alphas(0.04, 0.25))]
    [0.04, 0.25]
    """
    r2 = np.asarray(roughness, np.float64) ** 2
    keep = 1.0 - np.asarray(anisotropy, np.float64)
    a_max = r2 * np.sqrt(2.0 / (1.0 + keep ** 2))
    return keep * a_max, a_max


def _q16(x01: np.ndarray) -> np.ndarray:
    return np.round(np.clip(x01, 0.0, 1.0) * Q16).astype(np.uint16)


def _q8_srgb(linear01: np.ndarray) -> np.ndarray:
    return np.round(srgb_encode(linear01) * Q8).astype(np.uint8)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-30)


# ---------------------------------------------------------------- validation
ENCODE_BLOCK_TEXELS = 1 << 18
"""Texels validated and encoded at once (:func:`checked_maps`, :func:`encode_textures`): their float64
temporaries stay a few tens of MB at any texture size."""


def _map_arrays(svbrdf, source) -> tuple[dict, int]:
    """The five maps of ``svbrdf`` by name, as they are (arrays, or anything read by rows), their shapes checked."""
    maps = {
        "diffuse_albedo": (svbrdf.diffuse_albedo, 3),
        "specular_albedo": (svbrdf.specular_albedo, 3),
        "normal": (svbrdf.normal, 3),
        "tangent": (svbrdf.tangent, 3),
        "roughness": (svbrdf.roughness, 2),
    }
    res = None
    for name, (a, c) in maps.items():
        shape = tuple(np.shape(a)) if not hasattr(a, "shape") else tuple(a.shape)
        if len(shape) != 3 or shape[0] != shape[1] or shape[2] != c:
            raise InputError(f"{name} map has shape {shape}, expected (R, R, {c})", source)
        if res is None:
            res = shape[0]
        elif shape[0] != res:
            raise InputError(f"{name} map is {shape[0]}x{shape[1]}, other maps are {res}x{res}", source)
    if res < 1:
        raise InputError("maps are empty", source)
    return {name: a for name, (a, _) in maps.items()}, res


class _Checks:
    """The validity checks of :func:`checked_maps`, accumulated over blocks of rows and raised, in a fixed
    order, with figures over the whole maps (the same messages as one check of whole arrays)."""

    FINITE = ("diffuse_albedo", "specular_albedo", "normal", "tangent", "roughness")

    def __init__(self):
        self.nonfinite = set()
        self.bad = dict.fromkeys(("rho_d", "rho_s", "alpha", "n_unit", "t_unit", "n_z", "t_par"), 0)
        self.lo, self.hi = {}, {}
        self.clipped = 0
        self.rho_s_max = np.zeros(3)

    def _range(self, key, values):
        if values.size:
            self.lo[key] = min(self.lo.get(key, np.inf), float(values.min()))
            self.hi[key] = max(self.hi.get(key, -np.inf), float(values.max()))

    def block(self, raw: dict, mask: np.ndarray) -> dict:
        """Check one block of rows (``raw``: the maps' rows as float64, ``mask`` theirs); return it as
        :func:`checked_maps` does (normalised, clipped, masked texels neutralised)."""
        for name in self.FINITE:
            if not np.all(np.isfinite(raw[name][mask])):
                self.nonfinite.add(name)
        rho_d, rho_s, alpha = raw["diffuse_albedo"], raw["specular_albedo"], raw["roughness"]
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            self.bad["rho_d"] += int((mask & np.any((rho_d < -RHO_TOL) | (rho_d > 1 + RHO_TOL), axis=-1)).sum())
            self._range("rho_d", rho_d[mask])
            self.bad["rho_s"] += int((mask & np.any(rho_s < -RHO_TOL, axis=-1)).sum())
            self._range("rho_s", rho_s[mask])
            self.bad["alpha"] += int((mask & np.any((alpha <= 0) | (alpha > ALPHA_LIMIT), axis=-1)).sum())
            self._range("alpha", alpha[mask])
            for key, name in (("n", "normal"), ("t", "tangent")):
                length = np.linalg.norm(raw[name], axis=-1)
                self.bad[key + "_unit"] += int((mask & (np.abs(length - 1) > UNIT_TOL)).sum())
                self._range(key + "_unit", length[mask])
            n = _unit(raw["normal"])
            self.bad["n_z"] += int((mask & (n[..., 2] < MIN_NORMAL_Z)).sum())
            t = raw["tangent"]
            t = t - np.sum(t * n, axis=-1, keepdims=True) * n
            self.bad["t_par"] += int((mask & (np.linalg.norm(t, axis=-1) < 1e-3)).sum())
            t = _unit(t)
        self.clipped += int((mask & (np.any((rho_d < 0) | (rho_d > 1), axis=-1) | np.any(rho_s < 0, axis=-1))).sum())
        m3 = mask[..., None]
        out = {
            "rho_d": np.where(m3, np.clip(rho_d, 0.0, 1.0), 0.0),
            "rho_s": np.where(m3, np.maximum(rho_s, 0.0), 0.0),
            "n": np.where(m3, n, np.array([0.0, 0.0, 1.0])),
            "t": np.where(m3, t, np.array([1.0, 0.0, 0.0])),
            "ax": np.where(mask, alpha[..., 0], 1.0),
            "ay": np.where(mask, alpha[..., 1], 1.0),
        }
        if mask.any():
            self.rho_s_max = np.maximum(self.rho_s_max, out["rho_s"][mask].max(axis=0))
        return out

    @property
    def failed(self) -> bool:
        """Whether some check has failed so far (:meth:`raise_any` will raise)."""
        return bool(self.nonfinite) or any(self.bad.values())

    def raise_any(self, source) -> None:
        """Raise :class:`InputError` for the first failed check, in the order of :func:`checked_maps`."""
        for name in self.FINITE:
            if name in self.nonfinite:
                raise InputError(f"{name} map holds NaN or Inf in valid texels", source)
        b, lo, hi = self.bad, self.lo, self.hi
        if b["rho_d"]:
            raise InputError(f"diffuse_albedo outside [0, 1] in {b['rho_d']} texels "
                             f"(range {lo['rho_d']:.4g}..{hi['rho_d']:.4g})", source)
        if b["rho_s"]:
            raise InputError(f"specular_albedo is negative in {b['rho_s']} texels (min {lo['rho_s']:.4g})", source)
        if b["alpha"]:
            raise InputError(f"roughness (ax, ay) outside (0, 1] in {b['alpha']} texels "
                             f"(range {lo['alpha']:.4g}..{hi['alpha']:.4g})", source)
        for key, name in (("n", "normal"), ("t", "tangent")):
            if b[key + "_unit"]:
                raise InputError(f"{name} map is not unit length in {b[key + '_unit']} texels "
                                 f"(|v| {lo[key + '_unit']:.4g}..{hi[key + '_unit']:.4g})", source)
        if b["n_z"]:
            raise InputError(f"normal points into the sample (z <= 0) in {b['n_z']} texels", source)
        if b["t_par"]:
            raise InputError(f"tangent is parallel to the normal in {b['t_par']} texels", source)


def _row_blocks(res: int):
    """Slices of rows of an ``res`` x ``res`` map, :data:`ENCODE_BLOCK_TEXELS` texels (at least one row) each."""
    step = max(1, ENCODE_BLOCK_TEXELS // res)
    return (slice(r0, min(r0 + step, res)) for r0 in range(0, res, step))


def _checked_blocks(svbrdf, source):
    """``(checks, mask, size, blocks)``: the maps' whole-map checks (shapes, mask, sample size) done, and a
    generator of ``(rows, block)`` over blocks of rows, each block checked into ``checks``
    (:meth:`_Checks.block`); call ``checks.raise_any`` once it is exhausted."""
    maps, res = _map_arrays(svbrdf, source)
    mask = np.asarray(svbrdf.mask, bool)
    if mask.shape != (res, res):
        raise InputError(f"mask has shape {mask.shape}, maps are {res}x{res}", source)
    if not mask.any():
        raise InputError("mask is empty: no valid texel to export", source)
    size = np.asarray(svbrdf.sample_size_mm, np.float64).ravel()
    if size.shape != (2,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise InputError(f"sample_size_mm must be two positive numbers, got {size.tolist()}", source)
    checks = _Checks()

    def blocks():
        for rows in _row_blocks(res):
            raw = {name: np.asarray(a[rows], np.float64) for name, a in maps.items()}
            yield rows, checks.block(raw, mask[rows])

    return checks, mask, size, blocks()


def checked_maps(svbrdf, source=None) -> dict:
    """Validate an SVBRDF's maps and return float64 copies with masked texels neutralised.

    Checks shapes, finiteness, unit normals/tangents (within ``UNIT_TOL``, then renormalised),
    normals pointing out of the sample, tangents not parallel to normals (re-orthogonalised
    by Gram-Schmidt), alphas in (0, 1], rho_d in [0, 1] and rho_s >= 0 (within ``RHO_TOL``:
    clipped, and counted in ``clipped_texels``).  Raises
    :class:`InputError` naming ``source`` (the maps folder) and the problem.

    Returns a dict of (R, R, ...) float64 arrays ``rho_d, rho_s, n, t, ax, ay``, the bool
    ``mask``, ``sample_size_mm`` and ``clipped_texels``; masked-out texels hold rho = 0,
    n = +z, t = +x, ax = ay = 1.  (:func:`encode_textures` runs the same checks a block of rows
    at a time, without these whole copies.)
    """
    checks, mask, size, blocks = _checked_blocks(svbrdf, source)
    parts = [block for _, block in blocks]
    checks.raise_any(source)
    out = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    return {"clipped_texels": checks.clipped, **out, "mask": mask, "sample_size_mm": size}


# ---------------------------------------------------------------- encode / decode
ANISOTROPY_MODES = ("auto", "always", "never")


def encode_textures(svbrdf, source=None, anisotropy: str = "auto") -> MaterialTextures:
    """Quantised texture set of ``svbrdf`` (see the module docstring for the mapping).

    ``source`` names the maps folder in error messages.  ``anisotropy`` (one of
    ``ANISOTROPY_MODES``): ``"auto"`` carries the anisotropy unless every valid texel's strength
    code is 0; ``"always"`` carries it regardless; ``"never"`` drops it and stores the isotropic
    compromise ``(ax ay)^(1/4)`` as the roughness instead of ``sqrt(a_min)`` -- for viewers
    whose anisotropic lobe ignores the normal map (docs/materials.md).

    Works a block of rows at a time (:data:`ENCODE_BLOCK_TEXELS`): besides the integer textures it
    returns (39 bytes per texel), its memory does not grow with the maps, which may be anything read
    by rows (:class:`~svbrdf_tool.io.images.RowImage`); the specular colour, scaled by the maximum of
    rho_s, takes a second pass over that map.
    """
    if anisotropy not in ANISOTROPY_MODES:
        raise InputError(f"anisotropy must be one of {', '.join(ANISOTROPY_MODES)}; got {anisotropy!r}")
    mode = anisotropy
    checks, mask, _, blocks = _checked_blocks(svbrdf, source)
    res = mask.shape[0]
    masked = not bool(mask.all())
    tex = {key: np.empty((res, res, c), dtype) for key, c, dtype in (
        ("base_color", 4 if masked else 3, np.uint8), ("metallic_roughness", 3, np.uint16), ("normal", 3, np.uint16),
        ("anisotropy", 3, np.uint16), ("specular_color", 3, np.uint8), ("openpbr_roughness", 3, np.uint16),
        ("openpbr_tangent", 3, np.uint16))}
    tex["preview_roughness"] = np.empty((res, res), np.uint16)
    strength_code, alpha_lo, alpha_hi = 0, np.inf, -np.inf
    for rows, m in blocks:
        if checks.failed:  # the maps will be refused: check the remaining rows for the message, encode nothing
            continue
        valid = mask[rows]
        n, t = m["n"], m["t"]
        b = np.cross(n, t)
        roughness, strength, x_larger = anisotropy_from_alphas(m["ax"], m["ay"])
        d3 = np.where(x_larger[..., None], t, b)  # axis of the larger alpha, perpendicular to n
        d2 = d3[..., :2]
        dl = np.linalg.norm(d2, axis=-1, keepdims=True)
        # d is perpendicular to n (n.z > 0), so its projection onto the quad plane is never 0
        # unless n is nearly horizontal; fall back to +x there (strength is meaningless then).
        d2 = np.where(dl > 1e-9, d2 / np.maximum(dl, 1e-30), np.array([1.0, 0.0]))
        one, zero = np.ones(valid.shape), np.zeros(valid.shape)
        tex["base_color"][rows, :, :3] = _q8_srgb(m["rho_d"])
        if masked:
            tex["base_color"][rows, :, 3] = np.where(valid, Q8, 0)
        aniso = tex["anisotropy"][rows] = _q16(np.concatenate([d2 * 0.5 + 0.5, strength[..., None]], -1))
        if valid.any():
            strength_code = max(strength_code, int(aniso[..., 2][valid].max()))
            alpha_lo = min(alpha_lo, float(m["ax"][valid].min()), float(m["ay"][valid].min()))
            alpha_hi = max(alpha_hi, float(m["ax"][valid].max()), float(m["ay"][valid].max()))
        preview = np.sqrt(np.sqrt(m["ax"] * m["ay"]))  # alpha = sqrt(ax ay), roughness = sqrt(alpha)
        if mode == "never":
            roughness = preview
        r_open, a_open = openpbr_from_alphas(m["ax"], m["ay"])
        tex["metallic_roughness"][rows] = _q16(np.stack([one, roughness, zero], -1))
        tex["normal"][rows] = _q16(n * 0.5 + 0.5)
        tex["preview_roughness"][rows] = _q16(preview)
        tex["openpbr_roughness"][rows] = _q16(np.stack([r_open, a_open, zero], -1))
        tex["openpbr_tangent"][rows] = _q16(d3 * 0.5 + 0.5)
    checks.raise_any(source)

    factor = np.asarray(checks.rho_s_max, np.float64)  # per channel, over the valid texels
    rho_s_map = svbrdf.specular_albedo
    for rows in _row_blocks(res):
        rho_s = np.where(mask[rows][..., None], np.maximum(np.asarray(rho_s_map[rows], np.float64), 0.0), 0.0)
        tex["specular_color"][rows] = _q8_srgb(np.where(factor > 0, rho_s / np.where(factor > 0, factor, 1.0), 0.0))
    carried = {"auto": strength_code > 0, "always": True, "never": False}[mode]
    return MaterialTextures(
        **tex,
        specular_color_factor=factor,
        masked=masked,
        anisotropic=carried,
        stats={
            "resolution": int(res),
            "valid_texels": int(mask.sum()),
            "alpha_range": [alpha_lo, alpha_hi],
            "specular_albedo_max": [float(v) for v in factor],
            "albedo_clipped_texels": checks.clipped,
        },
    )


def srgb_decode(encoded01: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] to linear [0, 1] (IEC 61966-2-1), inverse of ``srgb_encode``."""
    c = np.asarray(encoded01, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def decode_textures(base_color, metallic_roughness, normal, anisotropy, specular_color,
                    specular_color_factor) -> dict:
    """Recover SVBRDF parameters from the texture images as a glTF viewer reads them.

    Arguments are the integer images (as read back from the PNG files) and the factor.
    Returns (R, R, ...) float64 arrays: ``rho_d`` (3), ``rho_s`` (3), ``n`` (3, unit),
    ``direction`` (3, unit axis of the larger alpha, perpendicular to ``n``; its sign is
    that of the stored tangent or bitangent), ``a_max`` and ``a_min``.
    """
    rho_d = srgb_decode(np.asarray(base_color, np.float64)[..., :3] / Q8)
    rho_s = srgb_decode(np.asarray(specular_color, np.float64)[..., :3] / Q8) * np.asarray(specular_color_factor)
    n = _unit(np.asarray(normal, np.float64)[..., :3] / Q16 * 2.0 - 1.0)
    an = np.asarray(anisotropy, np.float64) / Q16
    d2 = an[..., :2] * 2.0 - 1.0
    # lift the planar direction onto the shading plane (perpendicular to n) along z
    dz = -(n[..., 0] * d2[..., 0] + n[..., 1] * d2[..., 1]) / n[..., 2]
    direction = _unit(np.concatenate([d2, dz[..., None]], -1))
    r = np.asarray(metallic_roughness, np.float64)[..., 1] / Q16
    a_min, a_max = alphas_from_anisotropy(r, an[..., 2])
    return {"rho_d": rho_d, "rho_s": rho_s, "n": n, "direction": direction, "a_min": a_min, "a_max": a_max}


# ---------------------------------------------------------------- material texture size
DEFAULT_TEXTURE_SIZE = 2048
"""Largest side of the glTF/USD material textures by default (``reconstruct --texture-size``); larger maps are
reduced for the materials only (docs/materials.md, "Texture size"): WebGL 2 guarantees three.js textures of
2048 texels per side (its minimum ``MAX_TEXTURE_SIZE``), AR Quick Look's USDZ guidance is 2048 as well, and
the maps folder keeps the full resolution for tools that take more (Blender, usdview)."""


def material_factor(resolution: int, texture_size: int | None) -> int:
    """The integer reduction of ``resolution`` texels per side to at most ``texture_size`` (1: none).

    >>> material_factor(1024, 2048), material_factor(4096, 2048), material_factor(8192, 2048), material_factor(3000, 2048)
    (1, 2, 4, 2)
    """
    if texture_size is None or resolution <= texture_size:
        return 1
    return -(-int(resolution) // int(texture_size))


def reduced(svbrdf, texture_size: int | None):
    """``svbrdf`` with at most ``texture_size`` texels per side for the material textures (the same object when
    it is no larger).

    Blocks of ``f x f`` texels (:func:`material_factor`; the last row and column of blocks may be
    cut short) become one: the mean of their valid texels' albedos and alphas, their mean
    normal renormalised, their tangents' mean (each turned to the side of the block's first
    valid tangent: t and -t are the same frame) made orthogonal to it (the x axis made
    orthogonal where they cancel out); a block with no valid texel is masked out.  Expert,
    gate and residual maps are not carried.  Works one row of blocks at a time (memory: ``f``
    rows of the maps in float64).
    """
    R = svbrdf.resolution
    f = material_factor(R, texture_size)
    if f == 1:
        return svbrdf
    r = -(-R // f)
    pad = r * f - R
    out = {k: np.empty((r, r, c), np.float32) for k, c in (("rho_d", 3), ("rho_s", 3), ("n", 3), ("t", 3), ("alpha", 2))}
    valid = np.empty((r, r), bool)
    ez, ex = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    for i in range(r):
        rows = slice(i * f, min((i + 1) * f, R))
        h = rows.stop - rows.start

        def blocks(a):
            a = np.asarray(a[rows], np.float64)
            a = np.pad(a, ((0, f - h), (0, pad)) + ((0, 0),) * (a.ndim - 2))
            return a.reshape(f, r, f, *a.shape[2:]).swapaxes(0, 1).reshape(r, f * f, *a.shape[2:])

        w = blocks(svbrdf.mask)  # (r, f*f)
        count = w.sum(axis=1)
        ok = count > 0
        mean = lambda a: (blocks(a) * w[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
        n = _unit(mean(svbrdf.normal))
        tb = blocks(svbrdf.tangent)
        ref = tb[np.arange(r), np.argmax(w > 0, axis=1)]
        sign = np.where(np.einsum("bkc,bc->bk", tb, ref) < 0, -1.0, 1.0)
        t = orthogonal_tangent((tb * (sign * w)[..., None]).sum(axis=1), n, fallback=ex)
        v = ok[:, None]
        out["rho_d"][i] = np.where(v, mean(svbrdf.diffuse_albedo), 0.0)
        out["rho_s"][i] = np.where(v, mean(svbrdf.specular_albedo), 0.0)
        out["n"][i] = np.where(v, n, ez)
        out["t"][i] = np.where(v, t, ex)
        out["alpha"][i] = np.where(v, mean(svbrdf.roughness), 0.5)
        valid[i] = ok
    return replace(svbrdf, diffuse_albedo=out["rho_d"], specular_albedo=out["rho_s"], normal=out["n"],
                   tangent=out["t"], roughness=out["alpha"], mask=valid, expert=None, gate=None, residual=None)
