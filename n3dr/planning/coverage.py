"""Angular coverage of the object (the paper's Algorithm 1, Section III-A), pure functions.

Pipeline on one sparse cloud (world frame, z up, metres):

1. drop non-finite rows; optional floor cut (``planning.remove_below_z_m``);
2. C_obj: configured, or estimated robustly (:func:`estimate_centroid`, iterated medians);
3. keep the points within R_filter of C_obj (:func:`radius_mask`);
4. open3d DBSCAN at an eps from the cloud's spacing; keep the object's clusters — those mostly
   inside the object's box when it is known, else the largest one, ties broken by the cluster
   mean nearest C_obj (:func:`n3dr.planning.cluster.object_clusters_mask`); with an "auto" centroid, C_obj
   is then re-estimated from that cluster: x, y where its normals converge
   (:func:`normal_axis_centre`), z the middle of its trimmed height range (:func:`box_centre`) —
   a sector still missing from the cloud does not pull this towards the seen side;
5. normals: the cloud's own, else estimated with open3d; both are oriented away from C_obj
   (done before the re-estimate of step 4, and again after it);
6. the orbit is divided into ``slices`` fixed angular segments (by the azimuth about the
   object, equivalently by the yaw of a UAV that looks at it: ψ = azimuth + π), grouped into
   R regions of consecutive slices;
7. **visibility rule**: point p with outward normal n is visible from region k when
   (a) its azimuth about C_obj lies in region k's sector and
   (b) its surface faces the region's orbit arc: for at least one sample v of the arc
   (one per slice edge/centre, at the flight altitude) the angle between n and v − p is below
   ``planning.max_incidence_deg``;
8. S_k = |C_k|, the number of visible points of region k (:func:`algorithm1_scores`).

The gain policy's coverage of surface directions is in :mod:`~n3dr.planning.direction_coverage`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from n3dr.errors import InputError

TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class CoverageInput:
    """One coverage update: a world-frame sparse cloud and, optionally, the registered cameras.

    Attributes:
        points_m: (N, 3) points.
        normals: (N, 3) normals or None (then estimated).
        camera_centers_m: (M, 3) registered camera centres or None (the gain policy then
            counts every object point as well triangulated).
        iteration: the SfM merge this cloud came from (journalled), or None.
        capture_centers_m: (C, 3) where every image stored so far was taken (the pose at capture),
            or None: the view rule (:mod:`~n3dr.planning.view_coverage`) then uses the registered
            cameras. The live SfM registers a new region's images late; what has been photographed
            is known when the image is stored.
        capture_uavs: (C,) the UAV index of each capture position, or None: the arc rule's rings
            (:mod:`~n3dr.planning.view_coverage`) are then found from the heights.
    """

    points_m: np.ndarray
    normals: np.ndarray | None = None
    camera_centers_m: np.ndarray | None = None
    iteration: int | None = None
    capture_centers_m: np.ndarray | None = None
    capture_uavs: tuple[int, ...] | np.ndarray | None = None


@dataclass(frozen=True)
class OrbitGeometry:
    """The orbit and its regions (from ``mission`` and ``planning`` config).

    ``center_m`` is the orbit centre (x, y; z unused for the circle), ``centroid_m`` the
    configured object centroid or None for "auto".
    """

    center_m: tuple[float, float, float]
    radius_m: float
    altitude_m: float
    delta_z_m: float
    regions: int
    slices: int
    offset_rad: float = 0.0
    centroid_m: tuple[float, float, float] | None = None
    ring_altitudes_m: tuple[float, ...] = ()
    """Altitudes of every ring of the orbit (empty: one ring at ``altitude_m``); the visibility
    rule samples each region's arc on all of them."""
    top_ring: bool = False
    """The last ring is the one added above the object to see its top face
    (:attr:`~n3dr.planning.orbit.OrbitPlan.top_ring`): its arc rule has its own gap
    (``planning.view_top_ring_max_gap_deg``)."""

    @property
    def rings_m(self) -> tuple[float, ...]:
        """The ring altitudes the visibility rule uses (``altitude_m`` when none are given)."""
        return tuple(self.ring_altitudes_m) or (self.altitude_m,)

    @property
    def effective_slices(self) -> int:
        """Slices rounded up to a multiple of the region count (each region gets whole slices)."""
        per = -(-self.slices // self.regions)
        return per * self.regions

    @property
    def sector_rad(self) -> float:
        return TWO_PI / self.regions

    def region_center_azimuth(self, k: int | np.ndarray) -> np.ndarray | float:
        """Azimuth (rad) of the centre of region ``k``."""
        return self.offset_rad + (np.asarray(k) + 0.5) * self.sector_rad

    def orbit_point(self, azimuth_rad: float, z_m: float) -> np.ndarray:
        """(3,) point of the orbit circle at ``azimuth_rad`` and height ``z_m``."""
        c = self.center_m
        return np.array([c[0] + self.radius_m * np.cos(azimuth_rad), c[1] + self.radius_m * np.sin(azimuth_rad), z_m])

    def uav_altitude_m(self, i: int) -> float:
        """Altitude of UAV ``i``: the base altitude plus i·Δz."""
        return self.altitude_m + i * self.delta_z_m

    @property
    def n_rings(self) -> int:
        """Rings of the orbit plan (1–3)."""
        return len(self.rings_m)

    def cell_altitude_m(self, i: int, ring: int = 0) -> float:
        """Altitude of UAV ``i`` on ring ``ring``: that ring's altitude plus i·Δz
        (:meth:`~n3dr.planning.orbit.OrbitPlan.altitude_m`)."""
        return float(self.rings_m[ring]) + i * self.delta_z_m

    def ring_of_altitude(self, i: int, z_m: float) -> int:
        """The ring of UAV ``i`` nearest the height ``z_m`` (0 with one ring)."""
        if self.n_rings == 1:
            return 0
        return int(np.argmin([abs(z_m - self.cell_altitude_m(i, j)) for j in range(self.n_rings)]))


@dataclass(frozen=True)
class PreparedCloud:
    """The object's points after filtering and clustering.

    Attributes:
        points_m: (K, 3) object-cluster points. normals: (K, 3) unit, outward.
        centroid_m: (3,) C_obj used for filtering and azimuths.
        counts: numbers of points at each stage (input, finite, in R_filter, object).
    """

    points_m: np.ndarray
    normals: np.ndarray
    centroid_m: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)


# ----------------------------------------------------------------------------- validation


def as_cloud(points_m: np.ndarray, normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Check shapes and drop non-finite points. Returns ``(points (N', 3), normals (N', 3) | None)``.

    Normals with any zero or non-finite row are discarded as a whole (they get estimated).

    Raises :class:`InputError` when the arrays are not (N, 3) or disagree in length.
    """
    p = np.asarray(points_m, dtype=float)
    if p.size == 0:
        p = p.reshape(0, 3)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"point cloud must be an (N, 3) array, got shape {p.shape}")
    n = None
    if normals is not None:
        n = np.asarray(normals, dtype=float)
        if n.size == 0:
            n = n.reshape(0, 3)
        if n.shape != p.shape:
            raise InputError(f"normals shape {n.shape} does not match points shape {p.shape}")
    ok = np.isfinite(p).all(axis=1)
    p = p[ok]
    if n is not None:
        n = n[ok]
        norm = np.linalg.norm(n, axis=1)
        if not (np.isfinite(norm).all() and (norm > 1e-9).all()):
            n = None  # unusable normals (zeros, NaN): estimate them all rather than lose points
        else:
            n = n / norm[:, None]
    return p, n


# ----------------------------------------------------------------------------- filtering


def estimate_centroid(points_m: np.ndarray, orbit_center_m: np.ndarray, orbit_radius_m: float, r_filter_m: float, iterations: int = 5) -> np.ndarray:
    """Robust object centroid (3,) from a cloud (N, 3).

    Starts from the coordinate-wise median of the points inside the orbit cylinder (horizontal
    distance to the orbit centre below the orbit radius), then repeats ``iterations`` times:
    median of the points within R_filter of the current estimate. Medians ignore far clutter
    and floaters. Falls back to the orbit centre when no point is inside the orbit.
    """
    p = np.asarray(points_m, dtype=float)
    c0 = np.asarray(orbit_center_m, dtype=float)
    inside = np.linalg.norm(p[:, :2] - c0[:2], axis=1) < orbit_radius_m
    if not inside.any():
        return c0.copy()
    c = np.median(p[inside], axis=0)
    for _ in range(iterations):
        near = np.linalg.norm(p - c, axis=1) <= r_filter_m
        if not near.any():
            break
        c_new = np.median(p[near], axis=0)
        if np.allclose(c_new, c, atol=1e-9):
            break
        c = c_new
    return c


def box_centre(points_m: np.ndarray, trim_pct: float = 1.0) -> np.ndarray:
    """(3,) centre of the trimmed axis-aligned bounding box of ``points_m`` (N, 3).

    Used as C_obj of the object cluster: unlike the mean or the median it does not move
    towards the seen side when a sector of the object is still missing from the cloud.
    """
    lo = np.percentile(points_m, trim_pct, axis=0)
    hi = np.percentile(points_m, 100.0 - trim_pct, axis=0)
    return 0.5 * (lo + hi)


def normal_axis_centre(points_m: np.ndarray, normals: np.ndarray, trim: float = 0.2, min_points: int = 30) -> np.ndarray | None:
    """(2,) horizontal point closest (least squares) to the lines through the points along their normals.

    For a roughly star-shaped object the side normals converge on its vertical axis, so this
    estimate does not move when a sector of the object is still missing (unlike the mean, the
    median or the box centre). Each line is weighted by the squared horizontal length of its
    normal (the top and bottom hardly count); the ``trim`` fraction of lines farthest from the
    first solution is dropped and the system solved again. None when the lines do not fix a
    point (fewer than ``min_points`` usable normals, or all of them parallel).
    """
    p = np.asarray(points_m, dtype=float)[:, :2]
    n = np.asarray(normals, dtype=float)[:, :2]
    w = np.einsum("ij,ij->i", n, n)
    use = w > 0.25  # normals within 60 degrees of horizontal
    if use.sum() < min_points:
        return None
    p, n, w = p[use], n[use] / np.sqrt(w[use])[:, None], w[use]
    keep = np.ones(len(p), dtype=bool)
    x = None
    for _ in range(2):
        P = np.eye(2)[None] - n[keep, :, None] * n[keep, None, :]  # (k, 2, 2) projectors off each line
        A = (w[keep, None, None] * P).sum(axis=0)
        b = np.einsum("k,kij,kj->i", w[keep], P, p[keep])
        ev = np.linalg.eigvalsh(A)
        if ev[0] <= 1e-4 * ev[1] or ev[1] <= 0:
            return None
        x = np.linalg.solve(A, b)
        d = p - x
        resid = np.linalg.norm(d - np.einsum("ij,ij->i", d, n)[:, None] * n, axis=1)
        keep = resid <= np.quantile(resid, 1.0 - trim)
    return x


def radius_mask(points_m: np.ndarray, centroid_m: np.ndarray, r_filter_m: float) -> np.ndarray:
    """(N,) bool: points within ``r_filter_m`` of ``centroid_m`` (3,)."""
    return np.linalg.norm(np.asarray(points_m, dtype=float) - np.asarray(centroid_m, dtype=float), axis=1) <= r_filter_m


def object_cluster_mask(points_m: np.ndarray, centroid_m: np.ndarray, eps_m: float, min_points: int) -> np.ndarray:
    """(N,) bool: the object's DBSCAN cluster (open3d) of ``points_m`` (N, 3).

    The object's cluster is the largest; ties go to the cluster whose mean is nearest
    ``centroid_m``. DBSCAN noise (label −1) and smaller clusters (floaters) are dropped.
    """
    import open3d as o3d

    p = np.asarray(points_m, dtype=float)
    if len(p) == 0:
        return np.zeros(0, dtype=bool)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    labels = np.asarray(pc.cluster_dbscan(eps=eps_m, min_points=min_points, print_progress=False))
    valid = labels >= 0
    if not valid.any():
        return np.zeros(len(p), dtype=bool)
    ids, sizes = np.unique(labels[valid], return_counts=True)
    best = ids[sizes == sizes.max()]
    if len(best) > 1:
        dist = [np.linalg.norm(p[labels == i].mean(axis=0) - centroid_m) for i in best]
        best = best[int(np.argmin(dist))]
    else:
        best = best[0]
    return labels == best


def estimate_normals(points_m: np.ndarray, centroid_m: np.ndarray, radius_m: float, max_nn: int,
                     min_neighbors: int = 6, max_variation: float = 0.12) -> np.ndarray:
    """Unit normals (N, 3) for ``points_m`` (N, 3), oriented outward from ``centroid_m``.

    PCA of each point's neighbourhood (at most ``max_nn`` neighbours within ``radius_m``): the
    eigenvector of the smallest eigenvalue. Sparse or noisy near-RT clouds make that
    unreliable, so where the neighbourhood has fewer than ``min_neighbors`` points or is not
    flat (surface variation λ_min / Σλ above ``max_variation``; 1/3 is an isotropic blob) the
    normal is the horizontal direction away from the object's axis through ``centroid_m``
    (the direction an orbiting camera sees that point from) instead of a random one.
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points_m, dtype=float)
    c = np.asarray(centroid_m, dtype=float)
    if len(p) == 0:
        return np.zeros((0, 3))
    radial = p - c
    radial[:, 2] = 0.0
    flat = np.linalg.norm(radial, axis=1) < 1e-9
    radial[flat] = (p - c)[flat]
    radial[np.linalg.norm(radial, axis=1) < 1e-9] = (0.0, 0.0, 1.0)
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    k = int(min(max_nn, len(p)))
    if k < 3:
        return orient_outward(p, radial, c)
    dist, idx = cKDTree(p).query(p, k=k, distance_upper_bound=radius_m, workers=1)
    valid = np.isfinite(dist)  # (N, k) neighbours inside the radius (the point itself included)
    count = valid.sum(axis=1)
    idx = np.where(valid, idx, np.arange(len(p))[:, None])
    nb = p[idx]  # (N, k, 3), padded with the point itself
    w = valid[..., None].astype(float)
    mean = (nb * w).sum(axis=1) / np.maximum(count, 1)[:, None]
    d = (nb - mean[:, None, :]) * w
    cov = np.einsum("nki,nkj->nij", d, d) / np.maximum(count, 1)[:, None, None]
    evals, evecs = np.linalg.eigh(cov)  # ascending
    n = evecs[:, :, 0]
    variation = evals[:, 0] / np.maximum(evals.sum(axis=1), 1e-18)
    bad = (count < min_neighbors) | (variation > max_variation) | ~np.isfinite(n).all(axis=1)
    n[bad] = radial[bad]
    return orient_outward(p, n, c)


def orient_outward(points_m: np.ndarray, normals: np.ndarray, centroid_m: np.ndarray) -> np.ndarray:
    """Flip normals (N, 3) so that ``n · (p − C_obj) ≥ 0``; returns unit normals (N, 3)."""
    n = np.asarray(normals, dtype=float).copy()
    out = np.asarray(points_m, dtype=float) - np.asarray(centroid_m, dtype=float)
    flip = np.einsum("ij,ij->i", n, out) < 0
    n[flip] *= -1.0
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    norm[norm < 1e-12] = 1.0
    return n / norm


def prepare_cloud(
    inp: CoverageInput,
    geom: OrbitGeometry,
    *,
    r_filter_m: float,
    dbscan_eps_m: float,
    dbscan_min_points: int,
    normal_radius_m: float,
    normal_max_nn: int,
    remove_below_z_m: float | None = None,
    object_box_m: tuple[np.ndarray, np.ndarray] | None = None,
) -> PreparedCloud:
    """Steps 1–5 of the module docstring: filter, cluster (:mod:`~n3dr.planning.cluster`: adaptive
    eps, every cluster inside ``object_box_m`` when given), normals."""
    from n3dr.planning.cluster import object_clusters_mask

    n_in = int(np.asarray(inp.points_m).reshape(-1, 3).shape[0]) if np.asarray(inp.points_m).size else 0
    p, n = as_cloud(inp.points_m, inp.normals)
    counts = {"input": n_in, "finite": len(p)}
    if remove_below_z_m is not None and len(p):
        keep = p[:, 2] >= remove_below_z_m
        p, n = p[keep], (n[keep] if n is not None else None)
    if geom.centroid_m is not None:
        c = np.asarray(geom.centroid_m, dtype=float)
    elif len(p):
        c = estimate_centroid(p, np.asarray(geom.center_m, dtype=float), geom.radius_m, r_filter_m)
    else:
        c = np.asarray(geom.center_m, dtype=float)
    keep = radius_mask(p, c, r_filter_m) if len(p) else np.zeros(0, dtype=bool)
    p, n = p[keep], (n[keep] if n is not None else None)
    counts["in_r_filter"] = len(p)
    obj = object_clusters_mask(p, c, dbscan_eps_m, dbscan_min_points, object_box_m)
    p, n = p[obj], (n[obj] if n is not None else None)
    counts["object"] = len(p)
    n = estimate_normals(p, c, normal_radius_m, normal_max_nn) if n is None else orient_outward(p, n, c)
    if geom.centroid_m is None and len(p):
        c = box_centre(p)
        xy = normal_axis_centre(p, n)
        if xy is not None and np.linalg.norm(xy - c[:2]) <= r_filter_m:
            c = np.array([xy[0], xy[1], c[2]])
        n = orient_outward(p, n, c)
    return PreparedCloud(points_m=p, normals=n, centroid_m=c, counts=counts)


# ----------------------------------------------------------------------------- regions


def azimuths(points_m: np.ndarray, centroid_m: np.ndarray) -> np.ndarray:
    """(N,) azimuth in [0, 2π) of ``points_m`` (N, 3) about ``centroid_m`` (3,)."""
    d = np.asarray(points_m, dtype=float)[:, :2] - np.asarray(centroid_m, dtype=float)[:2]
    return np.mod(np.arctan2(d[:, 1], d[:, 0]), TWO_PI)


def region_of_azimuth(azimuth_rad: np.ndarray | float, regions: int, offset_rad: float = 0.0) -> np.ndarray:
    """Region index (int array, same shape) of azimuths (rad)."""
    a = np.mod(np.asarray(azimuth_rad, dtype=float) - offset_rad, TWO_PI)
    return np.minimum((a / (TWO_PI / regions)).astype(int), regions - 1)


def slice_of_yaw(yaw_rad: np.ndarray | float, geom: OrbitGeometry) -> np.ndarray:
    """Slice index of a UAV that looks at the object with ``yaw_rad``: azimuth = yaw + π."""
    a = np.mod(np.asarray(yaw_rad, dtype=float) + np.pi - geom.offset_rad, TWO_PI)
    s = geom.effective_slices
    return np.minimum((a / (TWO_PI / s)).astype(int), s - 1)


def slice_of_position(position_m: np.ndarray, geom: OrbitGeometry) -> int:
    """Slice index of a UAV at ``position_m`` (3,): by its azimuth about the orbit centre.

    The near-RT SfM's sections can use this: a merge when a UAV leaves its slice.
    """
    d = np.asarray(position_m, dtype=float)[:2] - np.asarray(geom.center_m, dtype=float)[:2]
    a = np.mod(np.arctan2(d[1], d[0]) - geom.offset_rad, TWO_PI)
    s = geom.effective_slices
    return int(min(int(a / (TWO_PI / s)), s - 1))


def region_of_slice(slice_index: np.ndarray | int, geom: OrbitGeometry) -> np.ndarray:
    """Region index of slice indices (regions are runs of consecutive slices)."""
    return np.asarray(slice_index) // (geom.effective_slices // geom.regions)


def arc_samples(geom: OrbitGeometry, k: int, z_m: float) -> np.ndarray:
    """(S+1, 3) samples of region ``k``'s orbit arc: every slice edge and centre, at height ``z_m``."""
    per = geom.effective_slices // geom.regions
    a0 = geom.offset_rad + k * geom.sector_rad
    az = a0 + np.linspace(0.0, geom.sector_rad, 2 * per + 1)
    return np.stack([geom.orbit_point(a, z_m) for a in az])


def visibility_from_viewpoints(points_m: np.ndarray, normals: np.ndarray, centroid_m: np.ndarray, geom: OrbitGeometry,
                               viewpoints_m: list[np.ndarray], max_incidence_deg: float, chunk: int = 16384) -> np.ndarray:
    """(R, N) bool: point j (in region k's azimuth sector) counts for region k when one of
    ``viewpoints_m[k]`` ((S_k, 3)) sees it within ``max_incidence_deg`` of its normal."""
    p = np.asarray(points_m, dtype=float)
    n = np.asarray(normals, dtype=float)
    vis = np.zeros((geom.regions, len(p)), dtype=bool)
    if len(p) == 0:
        return vis
    reg = region_of_azimuth(azimuths(p, centroid_m), geom.regions, geom.offset_rad)
    cos_max = np.cos(np.deg2rad(max_incidence_deg))
    for k, v in enumerate(viewpoints_m):
        if len(v) == 0:
            continue
        all_idx = np.flatnonzero(reg == k)
        for s in range(0, len(all_idx), chunk):  # bounded memory: chunk x S x 3 floats
            idx = all_idx[s : s + chunk]
            rays = v[None, :, :] - p[idx, None, :]  # (n, S, 3)
            rays /= np.linalg.norm(rays, axis=2, keepdims=True) + 1e-12
            vis[k, idx] = np.einsum("nsk,nk->ns", rays, n[idx]).max(axis=1) > cos_max
    return vis


def visibility(points_m: np.ndarray, normals: np.ndarray, centroid_m: np.ndarray, geom: OrbitGeometry, max_incidence_deg: float, chunk: int = 16384) -> np.ndarray:
    """(R, N) bool: point j is visible from region k (the visibility rule of the module docstring)."""
    views = [np.concatenate([arc_samples(geom, k, z) for z in geom.rings_m]) for k in range(geom.regions)]  # every ring
    return visibility_from_viewpoints(points_m, normals, centroid_m, geom, views, max_incidence_deg, chunk)


def algorithm1_scores(prepared: PreparedCloud, geom: OrbitGeometry, max_incidence_deg: float) -> np.ndarray:
    """S_k = |C_k| for every region: (R,) int."""
    return visibility(prepared.points_m, prepared.normals, prepared.centroid_m, geom, max_incidence_deg).sum(axis=1)


def voxel_downsample(points_m: np.ndarray, normals: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied ``voxel_m`` cube: ``(points (V, 3), normals (V, 3))``.

    The point nearest each voxel's centre represents it (with its normal). Counting voxels
    instead of points makes S_k saturate once a region's surface is covered, rather than grow
    with every image (repeated points of the same patch).
    """
    p = np.asarray(points_m, dtype=float)
    if len(p) == 0:
        return p.reshape(0, 3), np.asarray(normals, dtype=float).reshape(0, 3)
    q = p / float(voxel_m)
    cell = np.floor(q).astype(np.int64)
    off = np.linalg.norm(q - cell - 0.5, axis=1)
    order = np.lexsort((off, cell[:, 2], cell[:, 1], cell[:, 0]))
    cs = cell[order]
    first = np.ones(len(cs), dtype=bool)
    first[1:] = (cs[1:] != cs[:-1]).any(axis=1)
    keep = np.sort(order[first])
    return p[keep], np.asarray(normals, dtype=float)[keep]


def box_surface_samples(center_m: np.ndarray, half_m: np.ndarray, spacing_m: float = 0.01,
                        max_points: int = 20000) -> tuple[np.ndarray, np.ndarray, float]:
    """A regular grid on the surface of the box ``center ± half``: ``(points (P, 3), normals (P, 3), area_m2)``.

    The grid spacing is ``spacing_m``, coarsened so that at most ``max_points`` samples are made.
    """
    c = np.asarray(center_m, dtype=float)
    h = np.maximum(np.asarray(half_m, dtype=float), 1e-4)
    area = 8.0 * (h[0] * h[1] + h[1] * h[2] + h[0] * h[2])
    step = max(float(spacing_m), float(np.sqrt(area / max_points)))
    pts, nrm = [], []
    for ax in range(3):
        u, v = [a for a in range(3) if a != ax]
        nu, nv = max(1, int(np.ceil(2 * h[u] / step))), max(1, int(np.ceil(2 * h[v] / step)))
        gu = (np.arange(nu) + 0.5) / nu * 2 * h[u] - h[u]
        gv = (np.arange(nv) + 0.5) / nv * 2 * h[v] - h[v]
        U, V = np.meshgrid(gu, gv)
        for sign in (-1.0, 1.0):
            q = np.zeros((U.size, 3))
            q[:, u], q[:, v], q[:, ax] = U.ravel(), V.ravel(), sign * h[ax]
            n = np.zeros((U.size, 3))
            n[:, ax] = sign
            pts.append(c + q)
            nrm.append(n)
    return np.concatenate(pts), np.concatenate(nrm), float(area)


def visible_area_m2(center_m: np.ndarray, half_m: np.ndarray, centroid_m: np.ndarray, geom: OrbitGeometry,
                    max_incidence_deg: float) -> np.ndarray:
    """(R,) area of the object's box surface that the visibility rule assigns to each region, m².

    The box (centre ± half extent) stands in for the object's surface: it is what the
    operator measured (or the cloud's extent), and only ratios between regions matter to the
    automatic τ (:func:`auto_tau`).
    """
    p, n, area = box_surface_samples(center_m, half_m)
    vis = visibility(p, n, centroid_m, geom, max_incidence_deg)
    return area * vis.sum(axis=1) / float(len(p))


def auto_tau(scores: np.ndarray, areas_m2: np.ndarray, *, fraction: float, min_points: int, top: int = 1) -> tuple[np.ndarray, float]:
    """The automatic coverage threshold of every region: ``(τ_k (R,) int, ρ_ref points per m²)``.

    ρ_k = S_k / A_k is the point (voxel) density the SfM reached on region k's visible surface
    A_k; ρ_ref is the mean of the ``top`` largest ρ_k — the density this object and this camera
    give where the surface has been seen. A region counts as covered when it holds ``fraction``
    of that on its own visible surface: τ_k = max(``min_points``, ⌈fraction · ρ_ref · A_k⌉)
    (regions with no visible surface need nothing: τ_k = 0). So τ is target-specific, as the
    paper asks, and neither a texture-poor object nor a dense one makes it unreachable or trivial.
    """
    s = np.asarray(scores, dtype=float)
    a = np.asarray(areas_m2, dtype=float)
    rho = np.where(a > 0, s / np.maximum(a, 1e-12), 0.0)
    t = max(1, min(int(top), len(rho)))
    rho_ref = float(np.sort(rho)[::-1][:t].mean()) if len(rho) else 0.0
    tau = np.maximum(int(min_points), np.ceil(fraction * rho_ref * a)).astype(int)
    tau[a <= 0] = 0
    return tau, rho_ref
