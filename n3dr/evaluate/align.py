"""Alignment of a reconstruction to a reference (the paper's Section V), a similarity transform.

A reconstruction from SfM alone is in an arbitrary frame and scale; one written by
``n3dr reconstruct`` is metric and in the world frame and should need nothing. The search keeps
both possibilities and picks by fitness:

1. **Scale from bounding-box ratios** — each cloud's extents along its own principal axes
   (rotation-invariant); the scale is the median of the three extent ratios, so one axis cut
   short by a missing part does not decide it.
2. **Candidates** — (a) the identity (already aligned); (b) PCA orientation: principal axes of
   the reconstruction onto those of the reference, with the four sign combinations that keep a
   proper rotation (the sign of an eigenvector is arbitrary); (c) FPFH features and open3d's fast
   global registration (Zhou et al. 2016) of the scaled reconstruction.
3. **ICP refinement** of every candidate: point-to-point ICP with scale estimation
   (``TransformationEstimationPointToPoint(with_scaling=True)``), coarse to fine correspondence
   distances (5 %, 2 %, 1 % of the reference's bounding-box diagonal).
4. **Best by fitness** — the symmetric inlier F-score at 1 % of the diagonal (harmonic mean of the
   fraction of reconstruction points near the reference and of reference points near the
   reconstruction: a shrunken or partial overlap cannot win by one direction alone); ties go to
   the lower inlier RMSE.

The result maps reconstruction points into the reference frame: ``x_ref = s R x + t``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import product

import numpy as np
from scipy.spatial import cKDTree

from n3dr.evaluate.cloud import as_points

__all__ = ["AlignResult", "align_similarity", "apply_similarity", "pca_frame", "rigid_prealign"]

ICP_SCALES = (0.05, 0.02, 0.01)
"""ICP correspondence distances, fractions of the reference's bounding-box diagonal."""
FITNESS_FRACTION = 0.01


@dataclass(frozen=True)
class AlignResult:
    """Similarity ``x_ref = scale · R · x + t`` from the reconstruction to the reference frame."""

    T: np.ndarray
    """(4, 4) matrix [[sR, t], [0, 1]]."""
    scale: float
    fitness: float
    """Symmetric inlier F-score at ``threshold_m`` after alignment."""
    inlier_rmse_m: float
    threshold_m: float
    candidate: str
    """Which start won: identity, pca[±,±,±] or fgr."""
    candidates: dict[str, float] = field(default_factory=dict)
    """Fitness of every refined candidate."""

    @property
    def R(self) -> np.ndarray:
        return self.T[:3, :3] / self.scale

    @property
    def t(self) -> np.ndarray:
        return self.T[:3, 3]

    def to_dict(self) -> dict:
        return {"matrix": self.T.tolist(), "scale": self.scale, "rotation_deg": float(np.degrees(np.arccos(
            np.clip((np.trace(self.R) - 1) / 2, -1, 1)))), "translation_m": self.t.tolist(), "fitness": self.fitness,
            "inlier_rmse_m": self.inlier_rmse_m, "threshold_m": self.threshold_m, "candidate": self.candidate,
            "candidates": self.candidates}


def apply_similarity(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points`` (N, 3) mapped by the (4, 4) similarity ``T``."""
    return points @ T[:3, :3].T + T[:3, 3]


def pca_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(centroid (3,), axes (3, 3) columns = principal axes by decreasing variance, det +1,
    extents (3,) along them)``."""
    c = points.mean(axis=0)
    w, v = np.linalg.eigh(np.cov((points - c).T))
    v = v[:, np.argsort(w)[::-1]]
    if np.linalg.det(v) < 0:
        v[:, 2] = -v[:, 2]
    local = (points - c) @ v
    return c, v, local.max(axis=0) - local.min(axis=0)


def _sim(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = t
    return T


def _to_pcd(points: np.ndarray):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points)))


def _downsample(points: np.ndarray, voxel_m: float, max_points: int, rng: np.random.Generator) -> np.ndarray:
    pts = np.asarray(_to_pcd(points).voxel_down_sample(voxel_m).points)
    if len(pts) > max_points:
        pts = pts[rng.choice(len(pts), max_points, replace=False)]
    return pts


def _fitness(src: np.ndarray, tgt_tree: cKDTree, tgt: np.ndarray, T: np.ndarray, thr: float) -> tuple[float, float]:
    moved = apply_similarity(T, src)
    d_st, _ = tgt_tree.query(moved, k=1, distance_upper_bound=thr)
    d_ts, _ = cKDTree(moved).query(tgt, k=1, distance_upper_bound=thr)
    a, c = float(np.mean(np.isfinite(d_st))), float(np.mean(np.isfinite(d_ts)))
    f = 0.0 if a + c == 0 else 2 * a * c / (a + c)
    inl = d_st[np.isfinite(d_st)]
    return f, float(np.sqrt(np.mean(inl**2))) if len(inl) else float("inf")


def _icp(src, tgt, T0: np.ndarray, diag: float) -> np.ndarray:
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = T0
    for frac in ICP_SCALES:
        res = reg.registration_icp(src, tgt, frac * diag, T, reg.TransformationEstimationPointToPoint(with_scaling=True),
                                   reg.ICPConvergenceCriteria(max_iteration=40, relative_fitness=1e-7, relative_rmse=1e-7))
        T = np.asarray(res.transformation)
    return T


def rigid_prealign(recon_m: np.ndarray, reference_m: np.ndarray, *, fractions: tuple[float, ...] = (0.15, 0.05, 0.02),
                   max_points: int = 6000, seed: int = 0) -> np.ndarray:
    """Rigid (no scale) point-to-point ICP from the identity, correspondence distances ``fractions`` of the
    reference's diagonal: (4, 4) ``T`` taking a metric, roughly placed ``recon_m`` onto ``reference_m``.

    For a world-frame reconstruction shifted by a positioning bias and mixed with clutter around the
    object (a crop with room for the bias): a scaled alignment shrinks such a cloud onto the
    object (the experiment's coarse crops came out at scale 0.80–0.86), a rigid one cannot."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    rec = as_points(recon_m, "reconstruction")
    ref = as_points(reference_m, "reference")
    rng = np.random.default_rng(seed)
    diag = float(np.linalg.norm(ref.max(0) - ref.min(0)))
    src = _to_pcd(_downsample(rec, diag / 100.0, max_points, rng))
    tgt = _to_pcd(_downsample(ref, diag / 100.0, max_points, rng))
    T = np.eye(4)
    for frac in fractions:
        res = reg.registration_icp(src, tgt, frac * diag, T, reg.TransformationEstimationPointToPoint(with_scaling=False),
                                   reg.ICPConvergenceCriteria(max_iteration=40, relative_fitness=1e-7, relative_rmse=1e-7))
        T = np.asarray(res.transformation)
    return T


def _fgr(src_pts: np.ndarray, tgt_pts: np.ndarray, voxel: float, seed: int) -> np.ndarray:
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    feats = []
    clouds = []
    for p in (src_pts, tgt_pts):
        pc = _to_pcd(p)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
        feats.append(reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100)))
        clouds.append(pc)
    opt = reg.FastGlobalRegistrationOption(maximum_correspondence_distance=1.5 * voxel)
    res = reg.registration_fgr_based_on_feature_matching(clouds[0], clouds[1], feats[0], feats[1], opt)
    return np.asarray(res.transformation)


def align_similarity(recon_m: np.ndarray, reference_m: np.ndarray, *, seed: int = 0, use_fgr: bool = True,
                     max_points: int = 6000) -> AlignResult:
    """Best similarity from ``recon_m`` (N, 3) onto ``reference_m`` (M, 3); see the module doc."""
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    rec = as_points(recon_m, "reconstruction")
    ref = as_points(reference_m, "reference")
    rng = np.random.default_rng(seed)
    diag = float(np.linalg.norm(ref.max(0) - ref.min(0)))
    if diag <= 0:
        from n3dr.errors import InputError

        raise InputError("the reference has zero extent (all points coincide)")
    c_ref, ax_ref, ext_ref = pca_frame(ref)
    c_rec, ax_rec, ext_rec = pca_frame(rec)
    if not np.all(ext_rec > 0):
        from n3dr.errors import InputError

        raise InputError("the reconstruction is flat or a single point: it has no extent along some axis")
    s0 = float(np.median(ext_ref / ext_rec))
    voxel_ref = diag / 100.0
    ref_ds = _downsample(ref, voxel_ref, max_points, rng)
    rec_ds = _downsample(rec, voxel_ref / s0, max_points, rng)
    src, tgt = _to_pcd(rec_ds), _to_pcd(ref_ds)
    tree = cKDTree(ref_ds)

    starts: dict[str, np.ndarray] = {"identity": np.eye(4)}
    for signs in product((1, -1), repeat=3):
        D = np.diag(signs).astype(float)
        if np.linalg.det(D) < 0:
            continue
        R = ax_ref @ D @ ax_rec.T
        name = "pca[" + ",".join("+" if v > 0 else "-" for v in signs) + "]"
        starts[name] = _sim(s0, R, c_ref - s0 * R @ c_rec)
    if use_fgr:
        pre = _sim(s0, np.eye(3), c_ref - s0 * c_rec)  # scale about the centroid, centroids together
        try:
            T_f = _fgr(apply_similarity(pre, rec_ds), ref_ds, diag / 40.0, seed)
            starts["fgr"] = T_f @ pre
        except RuntimeError:  # too few features: the other candidates remain
            pass

    fit: dict[str, float] = {}
    best: tuple[float, float, str, np.ndarray] | None = None
    thr = FITNESS_FRACTION * diag
    for name, T0 in starts.items():
        T = _icp(src, tgt, T0, diag)
        f, rmse = _fitness(rec_ds, tree, ref_ds, T, thr)
        fit[name] = round(f, 6)
        if best is None or (f, -rmse) > (best[0], -best[1]):
            best = (f, rmse, name, T)
    assert best is not None
    f, rmse, name, T = best
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    R = T[:3, :3] / s
    u, _, vt = np.linalg.svd(R)  # re-orthonormalise the ICP's accumulated product
    T = _sim(s, u @ vt, T[:3, 3])
    return AlignResult(T, s, f, rmse, thr, name, fit)
