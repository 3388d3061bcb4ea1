"""Sparse specular inference: the network's specular lumitexel on the LEDs the GGX fit reads.

The latent transform's last layer (one output per LED) is ~93 % of the network's
cost at 12,288 LEDs, and the graph's optional ``specular_leds`` input evaluates
only the listed columns (docs/model-contract.md).  The fit reads, per texel, only
LEDs it can name from the texel's brightest LED (:mod:`svbrdf_tool.fitting.leds`, on the
device's tables of :mod:`svbrdf_tool.device.leds`):
the peak's 48 nearest, and lobe LEDs among a fixed coarse subset (one LED every
~37 mm on lightstage-12288) and a dense window around the peak (74 mm).  So, per
*block* of texels (:data:`BLOCK` rows, aligned like the fit's chunks):

1. **probe**: every :data:`PROBE_STRIDE`-th texel of the block is evaluated on
   the coarse subset only, giving each probe's coarse peak;
2. **block pass**: the block's LED set ``U`` is the coarse subset plus every LED
   within one coarse spacing more than the fit's window (111 mm) of a probe's
   coarse peak; all texels of the block are evaluated on ``U``; the other LEDs
   are set to 0;
3. **check**: a texel whose brightest LED in ``U`` has a core neighbour or a
   window LED outside ``U`` is evaluated again on all LEDs.

Every texel's fit then reads the same LEDs with the same values as on the full
lumitexel (up to the last float32 bit: the graph's values at an LED depend on
which columns it gathers), unless its brightest LED on the full lumitexel lies
outside ``U`` while a local maximum inside passes the check (a coarse LED would
have to miss the whole lobe).

The plan depends only on the block's own texels (probes are the block's rows
``0, 4, 8, ...``), so the maps do not depend on ``--chunk``.  Figures:
docs/performance.md.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..device.leds import LedTables, Windows, led_tables

BLOCK = 256
"""Texels per block (one LED set each); equal to ``chunks.CHUNK_QUANTUM``."""
PROBE_STRIDE = 4
"""Every this many texels of a block is a probe."""
MARGIN_SPACINGS = 1.0
"""The probes' windows are this many coarse spacings wider than the fit's."""
MIN_LEDS = 512
"""Devices with fewer LEDs are evaluated on all of them.  (Below a few thousand LEDs the
saving is small, but the path is the same one: lightstage-mini's 768 LEDs use it, so the
tests exercise it.)"""


@dataclass(frozen=True)
class SparsePlan:
    """Per-rig tables of the sparse evaluation: the fit's :class:`~svbrdf_tool.device.leds.LedTables` and the
    probes' wider windows."""

    tables: LedTables
    probe_window: Windows

    @property
    def n_leds(self) -> int:
        return self.tables.n_leds

    @property
    def coarse(self) -> np.ndarray:
        return self.tables.coarse

    @classmethod
    def build(cls, tables: LedTables, led_positions_mm: np.ndarray) -> "SparsePlan":
        pos = np.asarray(led_positions_mm, np.float64)
        radius = tables.window.radius_mm + MARGIN_SPACINGS * tables.coarse_spacing_mm
        return cls(tables=tables, probe_window=Windows.build(cKDTree(pos), pos, radius))

    def block_leds(self, coarse_peaks: np.ndarray) -> np.ndarray:
        """Sorted LED set ``U`` of a block: the coarse subset and the probes' windows around ``coarse_peaks``."""
        member = np.zeros(self.n_leds, bool)
        member[self.coarse] = True
        member[self.probe_window.gather(np.unique(np.asarray(coarse_peaks, np.int64)))[1]] = True
        return np.flatnonzero(member)

    def misses(self, leds: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Rows of ``values`` (B, len(leds)) whose fit would read an LED outside ``leds``."""
        member = np.zeros(self.n_leds, bool)
        member[leds] = True
        peak = leds[np.argmax(values, axis=1)]
        bad = ~member[self.tables.neighbours[peak]].all(axis=1)
        row, led = self.tables.window.gather(peak)
        bad |= np.bincount(row[~member[led]], minlength=peak.size) > 0
        return np.flatnonzero(bad)


def sparse_supported(net, n_leds: int) -> bool:
    """Whether the sparse evaluation applies: the graph has ``specular_leds`` and the device enough LEDs."""
    return bool(getattr(net, "supports_specular_leds", False)) and int(n_leds) >= MIN_LEDS


_PLANS: dict = {}


def plan_for(rig) -> SparsePlan:
    """The :class:`SparsePlan` of ``rig`` (cached per LED layout; building takes ~1 s at 12,288 LEDs).

    Its tables are the device's with :data:`~svbrdf_tool.device.leds.CORE_NEIGHBOURS` neighbours
    per LED, the ones the fit reads by default (``FitConfig.k_core_fine``).
    """
    pos = np.ascontiguousarray(rig.led_positions_mm, np.float64)
    key = hashlib.sha1(pos.tobytes()).hexdigest()
    plan = _PLANS.get(key)
    if plan is None:
        plan = SparsePlan.build(led_tables(rig.led_positions_mm), pos)
        if len(_PLANS) >= 4:
            _PLANS.pop(next(iter(_PLANS)))
        _PLANS[key] = plan
    return plan
