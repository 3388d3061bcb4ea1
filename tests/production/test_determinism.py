"""Determinism (docs/production.md): the same inputs and model give byte-identical outputs.

Tolerance: none; files are compared by sha256.  What makes it hold:

- chunks of texels start at multiples of ``chunks.CHUNK_QUANTUM`` (256, the
  fitting's own chunk), so the fit sees the same batches whatever ``--chunk``,
  ``--workers`` (each worker fits whole 256-texel chunks) or the executor;
- ``ChunkProcessor.infer`` recomputes a row that is alone in its expert's batch
  as a pair (ONNX Runtime's one-row kernel rounds differently from the batched one);
- images carry no timestamp (``io.images`` writes no DateTime).

Without the first two, 4 of 576 texels differed by up to 2e-6 in rho_d and 6e-5 in
rho_s at --chunk 333, and at --chunk 1 the normal moved by up to 0.03 (tangent flipped
on near-isotropic texels) (measured with both switched off).
The Ray executor is compared in test_ray.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from svbrdf_tool.chunks import CHUNK_QUANTUM, ChunkProcessor, aligned_chunk
from svbrdf_tool.reconstruct import reconstruct_to_folder

from ._util import REF_RES, maps_digest, tree_digest


def _report_without_timings(out_dir):
    doc = json.loads((out_dir / "report.json").read_text())
    doc.pop("timings_s")
    return doc


def test_two_runs_give_byte_identical_folders(prod_scan, prod_model, reference_out, tmp_path):
    """Every file of the output folder (maps, previews, viz, glTF, USD, the report page's pictures) is identical;
    report.json up to its timings; report.html shows the timings, so it is left out."""
    out = reconstruct_to_folder(prod_scan, tmp_path / "again", model=prod_model, resolution=REF_RES, workers=1,
                                progress=False)
    a, b = tree_digest(reference_out), tree_digest(out)
    for digest in (a, b):
        digest.pop("report.json"), digest.pop("report.html")
    assert a == b
    assert _report_without_timings(out) == _report_without_timings(reference_out)


@pytest.mark.parametrize(
    "workers,chunk,threads",
    [(2, 16384, 2), (1, 256, 1), (2, 1000, 2), (1, 7, 2)],
    ids=["workers2", "chunk256-threads1", "workers2-chunk1000", "chunk7"],
)
@pytest.mark.slow
def test_maps_do_not_depend_on_workers_chunk_or_threads(prod_scan, prod_model, reference_out, tmp_path, workers, chunk,
                                                        threads):
    """Against the reference (workers 1, chunk 16384, threads 2); REF_RES gives 576 texels = 3 fitting chunks,
    so two workers really split the fit."""
    out = reconstruct_to_folder(prod_scan, tmp_path / "o", model=prod_model, resolution=REF_RES, workers=workers,
                                chunk=chunk, threads=threads, materials=False, progress=False)
    assert maps_digest(out) == maps_digest(reference_out)


def test_inference_rows_do_not_depend_on_the_batch(prod_scan, prod_model):
    """A row alone in its expert's batch, or alone in the chunk, gets the values it gets in the whole set."""
    from svbrdf_tool.capture import ingest
    from svbrdf_tool.inference import load_model

    net = load_model(prod_model, threads=2)
    m = ingest(prod_scan, resolution=REF_RES, progress=False)
    gray, pos = m.rgb.mean(-1), m.positions_mm
    proc = ChunkProcessor(net, rig=None, patterns=np.zeros((net.n_patterns, net.n_leds)), n_experts=net.n_experts)
    whole = proc.infer(gray, pos)
    e = whole["expert"]
    for expert in np.unique(e):
        mine, others = np.flatnonzero(e == expert), np.flatnonzero(e != expert)
        for pick in (mine[:1], np.concatenate([mine[:1], others[:200]]), np.concatenate([mine[:2], others[:7]])):
            part = proc.infer(gray[pick], pos[pick])
            for k in ("diffuse", "specular", "expert", "gate"):
                assert np.array_equal(part[k], whole[k][pick]), (expert, len(pick), k)


def test_chunks_are_aligned_to_the_fitting_chunk():
    from svbrdf_tool.fitting.fit import FitConfig

    assert CHUNK_QUANTUM % FitConfig().chunk == 0, "the fitting chunk changed: CHUNK_QUANTUM must be a multiple of it"
    assert [aligned_chunk(c) for c in (1, 255, 256, 257, 1000, 16384)] == [256, 256, 256, 256, 768, 16384]
