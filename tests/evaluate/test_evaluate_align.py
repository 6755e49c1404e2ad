"""The alignment recovers a known similarity of a noisy, partial copy of the reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from n3dr.evaluate.align import align_similarity, apply_similarity
from n3dr.evaluate.io import sample_mesh_uniform


@pytest.mark.parametrize(("euler_deg", "scale", "shift"), [
    ((40.0, -70.0, 130.0), 0.6, (1.0, -2.0, 0.5)),
    ((170.0, 20.0, -95.0), 2.5, (-0.3, 0.4, 3.0)),
])
def test_alignment_recovers_a_similarity_with_noise_and_a_missing_part(solid, euler_deg, scale, shift) -> None:
    ref, _ = sample_mesh_uniform(*solid, 20_000, seed=1)
    part, _ = sample_mesh_uniform(*solid, 15_000, seed=2)
    part = part[part[:, 0] < 0.33]  # the sphere's far half and the box's end are missing (~20 %)
    noisy = part + np.random.default_rng(4).normal(scale=0.002, size=part.shape)  # 2 mm noise
    R = Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()
    moved = scale * noisy @ R.T + np.asarray(shift)
    res = align_similarity(moved, ref, seed=0)
    # the exact answer maps `moved` back: scale 1/s, rotation Rᵀ
    assert res.scale == pytest.approx(1.0 / scale, rel=0.01)
    angle = np.degrees(np.arccos(np.clip((np.trace(res.R @ R) - 1) / 2, -1, 1)))
    assert angle < 1.0
    # every point lands within 3 mm of where it came from (noise is 2 mm, the sample ~1 mm apart)
    err = np.linalg.norm(apply_similarity(res.T, scale * part @ R.T + np.asarray(shift)) - part, axis=1)
    assert float(np.mean(err)) < 0.003
    assert res.fitness > 0.7  # 80 % of the surface is there


def test_identity_wins_for_an_already_aligned_cloud(solid) -> None:
    ref, _ = sample_mesh_uniform(*solid, 10_000, seed=1)
    rec, _ = sample_mesh_uniform(*solid, 8_000, seed=5)
    res = align_similarity(rec, ref, seed=0)
    assert res.scale == pytest.approx(1.0, abs=0.005)
    assert np.linalg.norm(res.t) < 0.003
    assert res.candidates["identity"] >= max(res.candidates.values()) - 1e-3


def test_rigid_prealign_undoes_a_positioning_shift_despite_clutter(solid) -> None:
    """A metric world-frame cloud shifted 6 cm (a Loco bias), partial, with clutter within 15 cm
    of the object (a coarse crop): the rigid pre-alignment puts the object back, scale stays 1."""
    ref, _ = sample_mesh_uniform(*solid, 20_000, seed=1)
    part, _ = sample_mesh_uniform(*solid, 8_000, seed=2)
    part = part[part[:, 1] < 0.12]  # one side only, as a partial reconstruction sees it
    rng = np.random.default_rng(3)
    lo, hi = ref.min(0) - 0.15, ref.max(0) + 0.15
    clutter = rng.uniform(lo, hi, (len(part) // 4, 3))
    clutter = clutter[np.any((clutter < ref.min(0) - 0.03) | (clutter > ref.max(0) + 0.03), axis=1)]  # off the object
    shift = np.array([0.045, -0.03, 0.025])  # 6 cm
    cloud = np.concatenate([part + shift, clutter + shift])
    from n3dr.evaluate.align import rigid_prealign

    T = rigid_prealign(cloud, ref, seed=0)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-6)  # rigid: no scale
    err = np.linalg.norm(apply_similarity(T, part + shift) - part, axis=1)
    assert float(np.mean(err)) < 0.003  # within the 1 % voxel of the downsampled clouds
