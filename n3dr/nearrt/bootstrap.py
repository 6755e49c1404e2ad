"""Starting the live model: the first image pair (the two UAVs' offset front images, else the
widest verified pair that triangulates well), part of :class:`~n3dr.nearrt.live.LiveModel`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from n3dr.nearrt.config import SfmConfig


class BootstrapMixin:
    """The live model's bootstrap (uses its ``rec``, ``cfg``, ``order``, ``id_of``, ``uav_of``,
    ``prior_of``, ``pending``, ``ready``, ``image_root`` and the bootstrap bookkeeping
    ``_cache``, ``_pair_inliers``, ``_init_tried``, ``_init_tried_angle``, ``_auto_init_at``,
    ``_generation``)."""

    rec: Any
    cfg: SfmConfig
    order: list[str]
    id_of: dict[str, int]
    uav_of: dict[str, int]
    prior_of: dict[str, np.ndarray]
    pending: dict[int, int]
    ready: set[int]
    _cache: Any
    _pair_inliers: dict[tuple[int, int], int]
    _init_tried: set[tuple[int, int]]
    _init_tried_angle: set[tuple[tuple[int, int], float]]
    _auto_init_at: int
    _generation: int
    image_root: Path

    def _preferred_pair(self) -> tuple[int, int] | None:
        """The first ("front") images of the two UAVs, when two UAVs have images."""
        firsts: dict[int, int] = {}
        for name in self.order:
            u = self.uav_of.get(name, 0)
            if u not in firsts and self.id_of[name] in self.pending and self.id_of[name] in self.ready:
                firsts[u] = self.id_of[name]
        if len(firsts) >= 2:
            a, b = sorted(firsts)[:2]
            return firsts[a], firsts[b]
        return None

    def _bootstrap(self, mapper: Any, opts: Any) -> bool:
        mopts = opts.get_mapper()
        rec = pycolmap.Reconstruction()
        mapper.begin_reconstruction(rec)
        init = None
        pair = self._preferred_pair()
        if pair is not None and all(self._cache.exists_image(i) for i in pair):
            mopts.init_min_tri_angle = float(self.cfg.init_min_tri_angle_deg)
            try:  # the two front images may not overlap (UAVs starting apart): fall back
                rel = mapper.estimate_initial_two_view_geometry(mopts, pair[0], pair[1])
            except (IndexError, KeyError, ValueError, RuntimeError):
                rel = None
            if rel is not None:
                init = (pair, rel)
        mopts.init_min_tri_angle = float(self.cfg.init_auto_min_tri_angle_deg)
        if init is None:
            init = self._first_image_pair(mapper, mopts)
        n_ready = len([i for i in self.pending if i in self.ready])
        if init is None and n_ready >= 2 * max(self._auto_init_at, 4):
            # COLMAP's exhaustive search tries many pairs: only as the images double
            self._auto_init_at = n_ready
            found = mapper.find_initial_image_pair(mopts, -1, -1)
            if found is not None:
                init = found
        if init is None:
            mapper.end_reconstruction(True)
            return False
        (i1, i2), rel = init
        mapper.register_initial_image_pair(mopts, i1, i2, rel)
        tri = opts.get_triangulation()
        mapper.triangulate_image(tri, i1)
        mapper.triangulate_image(tri, i2)
        mapper.adjust_global_bundle(mopts, opts.get_global_bundle_adjustment())
        mapper.filter_points(mopts)
        mapper.filter_frames(mopts)
        if rec.num_reg_images() == 0 or rec.num_points3D() == 0:
            mapper.end_reconstruction(True)
            return False
        for i in (i1, i2):
            self.pending.pop(i, None)
            rec.extract_colors_for_image(i, str(self.image_root))
        self.rec = rec
        self._generation += 1
        return True

    def _pair_candidates(self) -> list[tuple[int, int]]:
        """Verified pairs of waiting images that could start the model, widest baseline first.

        Baseline: the distance of the two position priors when both have one, else the
        gap in capture order. Pairs already tried (at every angle) are left out.
        """
        cache = self._cache
        waiting = {i for i in self.pending if i in self.ready and cache.exists_image(i)}
        index = {self.id_of[n]: k for k, n in enumerate(self.order)}
        name_of = {i: n for n, i in self.id_of.items()}
        out = []
        for (a, b), n_inl in self._pair_inliers.items():
            if a not in waiting or b not in waiting or n_inl < self.cfg.init_min_num_inliers:
                continue
            if (a, b) in self._init_tried:
                continue
            pa, pb = self.prior_of.get(name_of[a]), self.prior_of.get(name_of[b])
            base = float(np.linalg.norm(pa - pb)) if pa is not None and pb is not None else 0.0
            out.append((base, abs(index.get(a, 0) - index.get(b, 0)), (a, b)))
        out.sort(key=lambda t: (t[0], t[1]), reverse=True)
        return [p for _, _, p in out]

    def _first_image_pair(self, mapper: Any, mopts: Any) -> tuple[tuple[int, int], Any] | None:
        """A verified pair of waiting images with a wide enough triangulation angle.

        The widest pairs first, two of them at ``init_auto_min_tri_angle_deg``, then up to
        ``init_max_attempts`` in all at ``init_min_tri_angle_deg``: in the virtual lab's
        orbit the background makes the median triangulation angle of even a 20-degree
        pair small, so only the lower bar passes there, 12-26 images into the capture,
        instead of no model until the first merge's from-scratch solve. A pair is tried
        once per bar.
        """
        tries = 0
        # the higher bar gets 2 of the attempts (the widest pairs), the lower bar the rest:
        # new verified pairs arrive with every image, and trying each at both bars in
        # turn left the lower one starved (500-image orbit: no model after 68 images)
        bars = ((self.cfg.init_auto_min_tri_angle_deg, 2), (self.cfg.init_min_tri_angle_deg, self.cfg.init_max_attempts))
        for angle, budget in bars:
            mopts.init_min_tri_angle = float(angle)
            for pair in self._pair_candidates():
                if tries >= budget:
                    break
                key = (pair, angle)
                if key in self._init_tried_angle:
                    continue
                self._init_tried_angle.add(key)
                if angle == self.cfg.init_min_tri_angle_deg:
                    self._init_tried.add(pair)
                tries += 1
                try:
                    rel = mapper.estimate_initial_two_view_geometry(mopts, pair[0], pair[1])
                except (IndexError, KeyError, ValueError, RuntimeError):
                    rel = None
                if rel is not None:
                    return pair, rel
        return None
