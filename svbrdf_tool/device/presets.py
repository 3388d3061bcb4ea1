"""Built-in devices (docs/design.md section 4).

``lightstage-12288``: the paper's box, exactly.  70 x 70 x 40 cm; a top panel
at z = 400 mm of 64 x 64 LEDs at x, y in {-315, -305, ..., 315} mm; four side
panels on the walls x = +-350 mm and y = +-350 mm, each 64 columns along the
wall at {-315, ..., 315} mm by 32 rows at z in {85, 95, ..., 395} mm; normals
into the box; 192 diffuse groups of 8 x 8 neighbouring LEDs of one panel; the
camera at (0, -450, 450) mm looking at the origin, image up towards +y,
1024 x 1024 pixels.

``lightstage-mini``: the same box with a 4x coarser LED pitch (40 mm): 16 x 16
on top and 16 x 8 per wall, 768 LEDs, 48 groups of 4 x 4; a 256 x 256 camera.
For fast tests and the ``tiny`` training config.

LED order (both): panel 0 = top, 1 = wall +x, 2 = wall -x, 3 = wall +y,
4 = wall -y; within a panel row-major.  Top panel: row 0 at +y, column 0 at -x
(the texture convention).  Walls: row 0 at the top (largest z), column 0 at the
most negative coordinate along the wall.  ``led_panel_rc`` holds (panel, row,
column).

Focal length (a choice, docs/design.md section 4 says "fills the image width with a margin of
about 5 %"): the sample's widest projected extent, its edge nearest the camera,
spans 95 % of the image width, so the whole sample is seen.
"""

from __future__ import annotations

import numpy as np

from .camera import look_at_camera
from .model import Device

CAMERA_CENTRE_MM = (0.0, -450.0, 450.0)
SAMPLE_SIZE_MM = (200.0, 200.0)
FILL_FRACTION = 0.95


def _box_leds(pitch_mm: float, half_extent_mm: float, wall_mm: float, top_z_mm: float, side_z_mm, group: int):
    along = np.arange(-half_extent_mm, half_extent_mm + 1e-9, pitch_mm)  # column / top coordinates
    n = along.size
    side_z = np.asarray(side_z_mm, float)[::-1]  # row 0 at the top
    pos, nrm, grp, prc = [], [], [], []
    # top panel: row r at y = +315 - pitch r, column c at x = -315 + pitch c
    rr, cc = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    rr, cc = rr.ravel(), cc.ravel()
    pos.append(np.stack([along[cc], along[::-1][rr], np.full(rr.size, top_z_mm)], 1))
    nrm.append(np.tile([0.0, 0.0, -1.0], (rr.size, 1)))
    groups_per_row = n // group
    grp.append((rr // group) * groups_per_row + cc // group)
    prc.append(np.stack([np.zeros_like(rr), rr, cc], 1))
    g0 = groups_per_row * (n // group)
    rs, cs = np.meshgrid(np.arange(side_z.size), np.arange(n), indexing="ij")
    rs, cs = rs.ravel(), cs.ravel()
    walls = [  # (panel, fixed axis, sign)
        (1, 0, +1.0),
        (2, 0, -1.0),
        (3, 1, +1.0),
        (4, 1, -1.0),
    ]
    side_groups = (side_z.size // group) * groups_per_row
    for panel, axis, sign in walls:
        p = np.zeros((rs.size, 3))
        p[:, axis] = sign * wall_mm
        p[:, 1 - axis] = along[cs]
        p[:, 2] = side_z[rs]
        normal = np.zeros(3)
        normal[axis] = -sign
        pos.append(p)
        nrm.append(np.tile(normal, (rs.size, 1)))
        grp.append(g0 + (rs // group) * groups_per_row + cs // group)
        prc.append(np.stack([np.full_like(rs, panel), rs, cs], 1))
        g0 += side_groups
    return (
        np.concatenate(pos),
        np.concatenate(nrm),
        np.concatenate(grp).astype(np.int64),
        np.concatenate(prc).astype(np.int64),
    )


def _camera(width: int):
    W, H = SAMPLE_SIZE_MM
    probe = look_at_camera(CAMERA_CENTRE_MM, (0, 0, 0), (0, 1, 0), width, width, 1.0)
    corners = np.array([[sx * W / 2, sy * H / 2, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    xc = corners @ probe.R.T + probe.t
    half_extent = np.max(np.abs(xc[:, 0] / xc[:, 2]))
    focal = FILL_FRACTION * width / (2 * half_extent)
    return look_at_camera(CAMERA_CENTRE_MM, (0, 0, 0), (0, 1, 0), width, width, focal)


def _device(name, pitch, group, side_rows_z, camera_px):
    pos, nrm, grp, prc = _box_leds(pitch, 315.0 if pitch == 10 else 300.0, 350.0, 400.0, side_rows_z, group)
    return Device(
        name=name,
        led_positions_mm=pos,
        led_normals=nrm,
        led_intensity=np.ones((pos.shape[0], 3)),
        led_groups=grp,
        led_panel_rc=prc,
        camera=_camera(camera_px),
        sample_size_mm=np.array(SAMPLE_SIZE_MM),
        radiometric_scale=1.0,
        color_matrix=np.eye(3),
    )


def lightstage_12288() -> Device:
    return _device("lightstage-12288", 10.0, 8, np.arange(85.0, 396.0, 10.0), 1024)


def lightstage_mini() -> Device:
    return _device("lightstage-mini", 40.0, 4, np.arange(100.0, 381.0, 40.0), 256)


DEVICE_PRESETS = {
    "lightstage-12288": lightstage_12288,
    "lightstage-mini": lightstage_mini,
}
