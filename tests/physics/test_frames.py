"""Shading frames (svbrdf_tool.physics.frames): orthonormal, right-handed, the Gram-Schmidt step every caller used."""

from __future__ import annotations

import numpy as np

from svbrdf_tool.physics import frame_matrix, orthogonal_tangent, shading_frame

ATOL_UNIT = 1e-12  # float64 unit length and orthogonality after one Gram-Schmidt step


def _vectors(n, seed):
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=(n, 3)) * rng.uniform(0.5, 2.0, (n, 1))  # not unit: shading_frame normalises
    tangent = rng.normal(size=(n, 3))
    return normal, tangent


def test_frame_is_orthonormal_and_right_handed(xp):
    normal, tangent = _vectors(200, 0)
    t, b, n = (xp.to_numpy(v) for v in shading_frame(xp.asarray(normal), xp.asarray(tangent)))
    for v in (t, b, n):
        np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0, atol=ATOL_UNIT)
    np.testing.assert_allclose(np.sum(t * n, -1), 0.0, atol=ATOL_UNIT)
    np.testing.assert_allclose(np.cross(n, t), b, atol=ATOL_UNIT)  # b = n x t
    np.testing.assert_allclose(n, normal / np.linalg.norm(normal, axis=-1, keepdims=True), atol=ATOL_UNIT)
    # t keeps the guess's direction within the tangent plane
    assert np.all(np.sum(t * tangent, -1) > 0)


def test_orthogonal_tangent_is_the_written_out_gram_schmidt_step():
    """Bit for bit the expression the fit, the simulator and the samplers wrote out before (their results stay)."""
    normal, tangent = _vectors(500, 1)
    n = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
    t = tangent - np.sum(tangent * n, -1, keepdims=True) * n
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    np.testing.assert_array_equal(orthogonal_tangent(tangent, n), t)
    f32 = orthogonal_tangent(tangent.astype(np.float32), n.astype(np.float32))
    assert f32.dtype == np.float32
    frame = np.stack([t, np.cross(n, t), n], -1)
    np.testing.assert_array_equal(frame_matrix(normal, tangent), frame)


def test_a_tangent_along_the_normal_falls_back():
    n = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    t = orthogonal_tangent(np.array([[0.0, 0.0, 3.0], [1.0, 1e-9, 0.0]]), n, fallback=np.array([0.0, 1.0, 0.0]))
    np.testing.assert_array_equal(t, [[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    # without a fallback an exactly parallel guess stays zero (never NaN)
    assert np.all(orthogonal_tangent(np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 1.0])) == 0)


def test_frame_matrix_defaults_to_the_world_x_axis():
    n = np.array([[0.0, 0.0, 1.0], [0.0, 0.6, 0.8], [1.0, 0.0, 0.0]])
    B = frame_matrix(n)
    np.testing.assert_allclose(B[0], np.eye(3), atol=ATOL_UNIT)
    np.testing.assert_allclose(B[1, :, 0], [1.0, 0.0, 0.0], atol=ATOL_UNIT)  # +x lies in that tangent plane
    np.testing.assert_allclose(B[2, :, 0], [0.0, 1.0, 0.0], atol=ATOL_UNIT)  # +x along the normal: +y instead
    np.testing.assert_allclose(np.einsum("nji,njk->nik", B, B), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=ATOL_UNIT)
