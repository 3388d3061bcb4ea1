"""The lightstage device: LEDs, camera, sample region and radiometry (docs/design.md section 4).

A :class:`Device` is read from ``device.json`` (+ an optional ``.npz`` of LED
arrays, :func:`device_from_json`), or built by a preset
(:data:`svbrdf_tool.device.presets.DEVICE_PRESETS`); :func:`svbrdf_tool.device.load_device`
takes either (:mod:`svbrdf_tool.device.load`).  Its :attr:`Device.fingerprint`
is the sha256 of the canonical content (geometry, radiometry, camera; not the
name), so two files describing the same device agree.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import os
import uuid
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, OutputError
from ..io.images import read_image, write_exr
from ..safety import check_output, path_too_long, shown_path
from ..schema import validate
from .camera import Camera

FORMAT = "svbrdf-tool/device"
MAX_LEDS = 100_000
MAX_NPZ_BYTES = 256 << 20
"""Largest LED arrays file read (100,000 LEDs of every array in float64 take 11 MB)."""
#: Largest magnitudes accepted (finite values beyond them are typos or unit mix-ups; numpy would overflow on them):
#: coordinates in mm (100 m), unnormalised normal components, LED intensities and matrix entries.
MAX_COORD_MM = 1e5
MAX_COMPONENT = 1e6
MAX_INTENSITY = 1e9
MAX_MATRIX_ENTRY = 1e7


@dataclass(frozen=True, eq=False)
class Device:
    """A calibrated near-field lightstage.

    Attributes
    ----------
    name : str
    led_positions_mm : (L, 3) float64
        LED centres, world frame (mm).
    led_normals : (L, 3) float64
        Unit LED normals, pointing into the box.
    led_intensity : (L, 3) float64
        Calibrated RGB intensity I_l (device units; default ones).
    led_groups : (L,) int64
        Group of each LED for the diffuse lumitexel (0 .. G-1).
    led_panel_rc : (L, 3) int64
        Panel, row and column of each LED, for unfolded pictures.
    camera : Camera
    sample_size_mm : (2,) float64
        Sample region width (x) and height (y), mm, centred at the origin.
    radiometric_scale : float
        Device units per camera unit per second of exposure.
    color_matrix : (3, 3) float64
        Camera RGB to device RGB (identity by default).
    angular_cos, angular_value : (T,) float64 or None
        Tabulated LED angular profile Psi(cos); ``None`` means Psi = 1.
    flat_field : (H, W, 3) float32 or None
        Camera values are divided by it (``None``: no flat field).
    """

    name: str
    led_positions_mm: np.ndarray
    led_normals: np.ndarray
    led_intensity: np.ndarray
    led_groups: np.ndarray
    led_panel_rc: np.ndarray
    camera: Camera
    sample_size_mm: np.ndarray = field(default_factory=lambda: np.array([200.0, 200.0]))
    radiometric_scale: float = 1.0
    color_matrix: np.ndarray = field(default_factory=lambda: np.eye(3))
    angular_cos: np.ndarray | None = None
    angular_value: np.ndarray | None = None
    flat_field: np.ndarray | None = None
    sources: tuple = field(default=(), repr=False)
    """``(label, path)`` of the device file, LED arrays and flat field this device was read from (none for a
    preset); :meth:`save` never writes over them (:mod:`svbrdf_tool.safety`)."""

    # ------------------------------------------------------------------ counts
    @property
    def n_leds(self) -> int:
        return int(self.led_positions_mm.shape[0])

    @property
    def n_groups(self) -> int:
        return int(self.led_groups.max()) + 1

    # ---------------------------------------------------------------- physics
    def angular_profile(self, cos_theta):
        """Psi_l(cos): the tabulated profile, linearly interpolated (1 if none)."""
        if self.angular_cos is None:
            return np.ones_like(np.asarray(cos_theta, dtype=float))
        return np.interp(cos_theta, self.angular_cos, self.angular_value)

    @functools.cached_property
    def group_matrix(self) -> np.ndarray:
        """(L, G) float32 averaging matrix: ``lumitexel @ group_matrix`` is the group mean."""
        L, G = self.n_leds, self.n_groups
        A = np.zeros((L, G), np.float32)
        A[np.arange(L), self.led_groups] = 1.0
        A /= A.sum(axis=0, keepdims=True)
        return A

    def texel_axes_mm(self, resolution: int) -> tuple[np.ndarray, np.ndarray]:
        """``(x, y)``, each (R,): the texel centres' x per grid column (from -x) and y per grid row (from +y), mm."""
        W, H = self.sample_size_mm
        return ((np.arange(resolution) + 0.5) * (W / resolution) - W / 2,
                H / 2 - (np.arange(resolution) + 0.5) * (H / resolution))

    def texel_positions_mm(self, resolution: int, rows: tuple[int, int] | None = None) -> np.ndarray:
        """(R*R, 3) texel centres, row-major (row 0 at +y, column 0 at -x), z = 0.

        ``rows=(r0, r1)``: only the texels of grid rows ``r0 <= i < r1`` ((r1 - r0) * R of them), the same
        values as that slice of the whole grid's.
        """
        r0, r1 = (0, resolution) if rows is None else (int(rows[0]), int(rows[1]))
        j, i = self.texel_axes_mm(resolution)
        x, y = np.meshgrid(j, i[r0:r1])
        return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=-1)

    # ------------------------------------------------------------ identity/IO
    @functools.cached_property
    def fingerprint(self) -> str:
        """sha256 over the canonical content (float64 little-endian arrays rounded to 1e-9, sorted keys)."""
        return _hash_parts(b"svbrdf-tool/device/v1", self._identity_parts())

    @functools.cached_property
    def lighting_fingerprint(self) -> str:
        """sha256 of what a network trained for this device depends on.

        The LEDs (positions, normals, intensities, angular profile, groups), the
        camera centre (the view direction of every texel) and the sample region.
        Camera intrinsics, resolution, distortion, radiometry and flat field are
        left out: ingestion turns any camera's photographs into the same device-unit
        measurements per texel, so one model serves every camera at that pose.
        """
        parts = {k: v for k, v in self._identity_parts().items()
                 if k.startswith(("led_", "angular_")) or k == "sample_size_mm"}
        parts["camera.centre_mm"] = self.camera.centre_mm
        return _hash_parts(b"svbrdf-tool/device-lighting/v1", parts)

    def _identity_parts(self) -> dict:
        parts = {
            "led_positions_mm": self.led_positions_mm,
            "led_normals": self.led_normals,
            "led_intensity": self.led_intensity,
            "led_groups": self.led_groups,
            "camera.K": self.camera.K,
            "camera.R": self.camera.R,
            "camera.t": self.camera.t,
            "camera.dist": self.camera.dist,
            "camera.size": np.array([self.camera.width, self.camera.height]),
            "sample_size_mm": self.sample_size_mm,
            "radiometric_scale": np.array([self.radiometric_scale]),
            "color_matrix": self.color_matrix,
        }
        if self.angular_cos is not None:
            parts["angular_cos"] = self.angular_cos
            parts["angular_value"] = self.angular_value
        if self.flat_field is not None:
            parts["flat_field"] = self.flat_field
        return parts

    def to_json(self, arrays_file: str | None = None) -> dict:
        leds: dict = {"count": self.n_leds}
        if arrays_file:
            leds["arrays"] = arrays_file
        else:
            leds.update(
                positions_mm=self.led_positions_mm.tolist(),
                normals=self.led_normals.tolist(),
                intensity=self.led_intensity.tolist(),
                groups=self.led_groups.tolist(),
                panel_rc=self.led_panel_rc.tolist(),
            )
        if self.angular_cos is not None:
            leds["angular_profile"] = {"cos": self.angular_cos.tolist(), "value": self.angular_value.tolist()}
        doc = {
            "format": FORMAT,
            "version": 1,
            "name": self.name,
            "leds": leds,
            "camera": self.camera.to_json(),
            "sample": {"size_mm": np.asarray(self.sample_size_mm, float).tolist()},
            "radiometry": {"scale": float(self.radiometric_scale), "color_matrix": self.color_matrix.tolist()},
        }
        return doc

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path`` (device.json) with the LED arrays in ``<stem>.npz`` beside it.

        A flat field, if any, is written as ``<stem>_flat_field.exr``.  A device file is a
        calibration, so nothing is ever replaced: refused (:class:`~svbrdf_tool.errors.OutputError`,
        nothing written) when one of these files already exists (a dangling symlink too), or is,
        contains or lies inside a file this device was read from (:attr:`sources`).  The files
        are written under hidden temporary names and renamed into place, device.json last, so
        a failure leaves none of them.
        """
        given, path = path, Path(path)
        if path.suffix.lower() == ".npz":
            raise OutputError("a device file's name must not end in .npz: its LED arrays go to <name>.npz beside it",
                              path)
        npz = path.with_suffix(".npz")
        ff = path.with_name(path.stem + "_flat_field.exr") if self.flat_field is not None else None
        targets = [p for p in (npz, ff, path) if p is not None]  # in the order they are put in place
        check_output([os.fspath(given), *targets[:-1]], self.sources)  # named as given in a refusal
        for p in [path, *targets[:-1]]:
            if os.path.lexists(p):
                raise OutputError("exists; a device file and its arrays are a calibration and are never replaced "
                                  "(remove it yourself or choose another name)", p)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"cannot create folder ({e.strerror})", path.parent) from None
        tag = uuid.uuid4().hex[:8]
        temps = {p: p.with_name(f".{p.stem}.tmp-{tag}{p.suffix}") for p in targets}  # suffix kept: EXR by name
        placed = []
        try:
            with open(temps[npz], "wb") as f:  # a file object: savez would add ".npz" to a name
                np.savez_compressed(f, positions_mm=self.led_positions_mm, normals=self.led_normals,
                                    intensity=self.led_intensity, groups=self.led_groups, panel_rc=self.led_panel_rc)
            doc = self.to_json(arrays_file=npz.name)
            if ff is not None:
                write_exr(temps[ff], self.flat_field)
                doc["radiometry"]["flat_field"] = ff.name
            temps[path].write_text(json.dumps(doc, indent=1) + "\n")
            for p in targets:
                os.rename(temps[p], p)
                placed.append(p)
        except BaseException as e:
            for p in [*temps.values(), *placed]:
                with contextlib.suppress(OSError):
                    os.unlink(p)
            if not isinstance(e, OSError):
                raise
            raise OutputError(f"cannot write the device file ({e.strerror or e}); nothing was written", path) from None
        return path


def _hash_parts(tag: bytes, parts: dict) -> str:
    h = hashlib.sha256()
    h.update(tag)
    for key in sorted(parts):
        a = np.ascontiguousarray(parts[key])
        # floats rounded to 1e-9 so that last-bit differences between platforms
        # (e.g. a computed focal length or rotation) do not change the identity
        a = a.astype("<i8") if a.dtype.kind in "iu" else (np.round(a.astype("<f8"), 9) + 0.0)
        h.update(key.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _inside(base_dir: Path, rel: str, field_name: str, path) -> Path:
    """``base_dir / rel``, refused when it leaves ``base_dir`` (absolute, ``..``, a symlink out) or is too long."""
    if "\x00" in rel or os.path.isabs(rel) or rel.startswith(("/", "\\")) or ".." in rel.replace("\\", "/").split("/"):
        raise InputError(f"{field_name}: path '{rel}' must stay inside the device file's folder", path)
    root = os.path.realpath(base_dir)
    too_long = path_too_long(os.path.join(root, rel))
    if too_long:
        raise InputError(f"{field_name}: path '{shown_path(rel)}' is too long for the file system ({too_long})", path)
    target = os.path.realpath(os.path.join(root, rel))
    if os.path.commonpath([root, target]) != root:
        raise InputError(f"{field_name}: path '{rel}' resolves to {target}, outside the device file's folder", path)
    return Path(target)


def _npz_member(npz, key: str, npz_path, shape_tail, n):
    """Read ``key`` of an .npz after checking its header's shape (a huge header is refused before allocating)."""
    try:
        with npz.zip.open(key + ".npy") as f:
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, _ = read(f)
    except Exception as e:
        raise InputError(f"leds.{key}: cannot read array header ({type(e).__name__}: {e})", npz_path) from None
    want_n = n if n is not None else MAX_LEDS
    if len(shape) != 1 + len(shape_tail) or tuple(shape[1:]) != tuple(shape_tail) or not (
            0 < shape[0] <= want_n if n is None else shape[0] == n):
        want = (n if n is not None else f"1..{MAX_LEDS}",) + tuple(shape_tail)
        raise InputError(f"leds.{key} has shape {tuple(shape)}, expected {want}", npz_path)
    try:
        return npz[key]
    except Exception as e:
        raise InputError(f"leds.{key}: cannot read array ({type(e).__name__}: {e})", npz_path) from None


def _array(doc_leds: dict, npz, key: str, path, shape_tail, dtype, default=None, n=None):
    if key in doc_leds:
        a = np.asarray(doc_leds[key], dtype=dtype)
    elif npz is not None and key in npz.files:
        where = getattr(npz, "_svbrdf_path", path)
        member = _npz_member(npz, key, where, shape_tail, n)
        if member.dtype.kind not in "biuf":
            raise InputError(f"leds.{key} holds {member.dtype} values, not numbers", where)
        a = np.asarray(member, dtype=dtype)
    elif default is not None:
        return default
    else:
        raise InputError(f"leds.{key} is missing", path)
    if a.shape[1:] != tuple(shape_tail) or (n is not None and a.shape[0] != n):
        want = (n if n is not None else "L",) + tuple(shape_tail)
        raise InputError(f"leds.{key} has shape {a.shape}, expected {want}", path)
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise InputError(f"leds.{key} holds NaN or Inf", path)
    return a


def _bounded(name: str, a, limit: float, path, unit: str = ""):
    """``a`` as float64, refused with one line when any magnitude exceeds ``limit`` (or is not finite)."""
    a = np.asarray(a, np.float64)
    if a.size and not np.all(np.abs(a) <= limit):
        worst = a.ravel()[np.argmax(np.where(np.isfinite(a.ravel()), np.abs(a.ravel()), np.inf))]
        raise InputError(f"{name} holds {worst:g}{unit}; magnitudes up to {limit:g}{unit} are allowed", path)
    return a


def device_from_json(doc: dict, path=None, base_dir: Path | None = None) -> Device:
    """Build a :class:`Device` from a parsed, schema-valid device document."""
    try:
        return _device_from_json(doc, path, base_dir)
    except OverflowError as e:  # e.g. an integer of 400 digits where a coordinate or an index belongs
        raise InputError(f"a number is out of range ({e})", path) from None


def _device_from_json(doc: dict, path=None, base_dir: Path | None = None) -> Device:
    validate(doc, "device", path)
    base_dir = Path(base_dir) if base_dir is not None else Path(".")
    leds = doc["leds"]
    npz = None
    sources = [] if path is None else [("device file", os.fspath(path))]
    if "arrays" in leds:
        npz_path = _inside(base_dir, leds["arrays"], "leds.arrays", path)
        sources.append(("device file's arrays", os.fspath(npz_path)))
        if leds.get("count", 0) > MAX_LEDS:
            raise InputError(f"leds.count {leds['count']} exceeds the limit of {MAX_LEDS}", path)
        if not npz_path.is_file():  # missing, a folder, or a FIFO np.load would wait on forever
            raise InputError("LED arrays file not found or not a regular file (leds.arrays)", npz_path)
        if npz_path.stat().st_size > MAX_NPZ_BYTES:
            raise InputError(f"LED arrays file is over {MAX_NPZ_BYTES >> 20} MiB (leds.arrays)", npz_path)
        try:  # read whole: np.load leaks its file handle when the archive's directory is damaged
            npz = np.load(io.BytesIO(npz_path.read_bytes()), allow_pickle=False)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise InputError(f"cannot read LED arrays ({e})", npz_path) from None
        if not hasattr(npz, "files"):  # a plain .npy, not an archive
            raise InputError("leds.arrays must name an .npz archive", npz_path)
        npz._svbrdf_path = npz_path  # named in errors about its members (see _array)
    try:  # the archive is closed whatever its members hold (a truncated member raises in _array)
        pos = _bounded("leds.positions_mm", _array(leds, npz, "positions_mm", path, (3,), np.float64), MAX_COORD_MM, path,
                       " mm")
        n = pos.shape[0]
        if n == 0 or n > MAX_LEDS:
            raise InputError(f"device has {n} LEDs; 1 to {MAX_LEDS} are allowed", path)
        if "count" in leds and leds["count"] != n:
            raise InputError(f"leds.count is {leds['count']} but {n} LED positions are given", path)
        normals = _bounded("leds.normals", _array(leds, npz, "normals", path, (3,), np.float64, n=n), MAX_COMPONENT, path)
        lengths = np.linalg.norm(normals, axis=1)
        if np.any(lengths < 1e-6):
            raise InputError("leds.normals holds a zero vector", path)
        normals = normals / lengths[:, None]
        intensity = _bounded("leds.intensity", _array(leds, npz, "intensity", path, (3,), np.float64, default=np.ones((n, 3)),
                                                      n=n), MAX_INTENSITY, path)
        if np.any(intensity < 0):
            raise InputError("leds.intensity must be >= 0", path)
        groups = _array(leds, npz, "groups", path, (), np.int64, default=np.arange(n), n=n)
        if groups.min() < 0:
            raise InputError("leds.groups must be >= 0", path)
        used = np.unique(groups)
        if used.size != groups.max() + 1:
            raise InputError("leds.groups must use every index from 0 to G-1", path)
        panel_rc = _array(leds, npz, "panel_rc", path, (3,), np.int64, default=np.stack([np.zeros(n, int), np.zeros(n, int), np.arange(n)], 1), n=n)
    finally:
        if npz is not None:
            npz.close()
    ang_cos = ang_val = None
    if "angular_profile" in leds:
        ang_cos = np.asarray(leds["angular_profile"]["cos"], float)
        ang_val = _bounded("leds.angular_profile.value", leds["angular_profile"]["value"], MAX_INTENSITY, path)
        if ang_cos.shape != ang_val.shape or np.any(np.diff(ang_cos) <= 0):
            raise InputError("leds.angular_profile: cos must increase and match value in length", path)
    cam = doc["camera"]
    K = _bounded("camera.K", cam["K"], MAX_MATRIX_ENTRY, path)
    R = _bounded("camera.R", cam["R"], MAX_MATRIX_ENTRY, path)
    if abs(np.linalg.det(R) - 1) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
        raise InputError("camera.R is not a rotation matrix", path)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError("camera.K must have positive focal lengths", path)
    camera = Camera(
        width=int(cam["width"]),
        height=int(cam["height"]),
        K=K,
        R=R,
        t=_bounded("camera.t", cam["t"], MAX_COORD_MM, path, " mm"),
        dist=_bounded("camera.distortion", cam.get("distortion", [0, 0, 0, 0, 0]), MAX_MATRIX_ENTRY, path),
    )
    rad = doc.get("radiometry", {})
    cm = _bounded("radiometry.color_matrix", rad.get("color_matrix", np.eye(3)), MAX_MATRIX_ENTRY, path)
    flat = None
    if "flat_field" in rad:
        flat_path = _inside(base_dir, rad["flat_field"], "radiometry.flat_field", path)
        sources.append(("device file's flat field", os.fspath(flat_path)))
        flat = read_image(flat_path, channels=3)
        if flat.shape[:2] != (camera.height, camera.width):
            raise InputError(
                f"radiometry.flat_field is {flat.shape[1]}x{flat.shape[0]}, camera is {camera.width}x{camera.height}",
                path,
            )
        if not np.all(np.isfinite(flat)) or np.any(flat <= 0):
            raise InputError("radiometry.flat_field must be finite and > 0", path)
    return Device(
        name=doc["name"],
        led_positions_mm=pos,
        led_normals=normals,
        led_intensity=intensity,
        led_groups=groups,
        led_panel_rc=panel_rc,
        camera=camera,
        sample_size_mm=np.asarray(doc["sample"]["size_mm"], float),
        radiometric_scale=float(_bounded("radiometry.scale", rad.get("scale", 1.0), MAX_INTENSITY, path)),
        color_matrix=cm,
        angular_cos=ang_cos,
        angular_value=ang_val,
        flat_field=flat,
        sources=tuple(sources),
    )
