"""Merge triggers (the paper's) and match-candidate selection: pure logic, no I/O."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class MergeTrigger:
    """Decides when the images received so far are merged into the model.

    * ``section``: a UAV's frame carries a different section than its previous frame
      (the UAV left a section: merge the images captured before this frame);
    * ``idle``: no image has arrived for ``idle_merge_s`` seconds.
    """

    idle_merge_s: float
    min_images: int = 1
    """A section change with fewer pending images is not a merge (it waits for the next)."""
    _section_of: dict[int, int | None] = field(default_factory=dict)
    _last_arrival_s: float | None = None
    pending: int = 0
    """Images received since the last merge."""

    def on_frame(self, uav: int, section: int | None, now_s: float) -> str | None:
        """Call for each new frame *before* counting it; returns ``"section"`` when a merge is due."""
        reason = None
        if uav in self._section_of and section != self._section_of[uav] and self.pending >= max(self.min_images, 1):
            reason = "section"
        self._section_of[uav] = section
        self._last_arrival_s = now_s
        return reason

    def on_section(self, uav: int, section: int | None) -> str | None:
        """A UAV's position (not a frame) shows it entered ``section``: ``"section"`` when a merge is due.

        Unlike :meth:`on_frame` it does not count as an arrival (the idle timer keeps running).
        """
        reason = None
        if uav in self._section_of and section != self._section_of[uav] and self.pending >= max(self.min_images, 1):
            reason = "section"
        self._section_of[uav] = section
        return reason

    def on_last_image(self, uav: int, min_images: int | None = None) -> str | None:
        """The UAV's frame just counted is its last in its section (its capture rule puts the next
        one beyond the section boundary): ``"section"`` when a merge is due — at least ``min_images``
        pending (default :attr:`min_images`) — now instead of when its position or next frame shows
        the crossing. The UAV's section is not changed, so if no merge was due the crossing still
        triggers one later (the fallback)."""
        need = self.min_images if min_images is None else min_images
        return "section" if uav in self._section_of and self.pending >= max(need, 1) else None

    def count(self) -> None:
        """Count the frame just seen (after a possible merge was scheduled)."""
        self.pending += 1

    def idle_due(self, now_s: float) -> bool:
        """True when images are waiting and none has arrived for ``idle_merge_s``."""
        return (
            self.pending > 0
            and self._last_arrival_s is not None
            and now_s - self._last_arrival_s >= self.idle_merge_s
        )

    def merged(self) -> None:
        self.pending = 0


def select_match_candidates(
    prior_m: tuple[float, float, float] | None,
    priors: list[tuple[float, float, float] | None],
    *,
    n_neighbors: int,
    n_recent: int,
    n_recent_no_prior: int,
    loop_stride: int,
    loop_max: int,
    n_wide: int = 0,
    wide_distance_m: float = 0.35,
    uav: int | None = None,
    uavs: list[int] | None = None,
) -> list[int]:
    """Indices into ``priors`` (the images ingested so far, in order) to match a new image with.

    "Recent" images are the latest ones of the new image's own UAV when ``uav`` and ``uavs``
    (the UAV of each ingested image) are given, else the latest of all: with two UAVs on
    opposite sides of the orbit the other UAV's latest frames show the object's far side, and
    none of those pairs verified (141 of 141 in a static 2-UAV mission, each a wasted match).

    With a position prior: the ``n_neighbors`` nearest images by position (the recent ones
    count among them), plus the ``n_recent`` latest (for noisy priors: the UAV's own previous
    frames overlap whatever the prior says), plus the ``n_wide`` others whose distance is
    closest to ``wide_distance_m`` (no nearer than half of it): wider baselines than the
    nearest neighbours give, which the bootstrap needs when the capture is dense (at 500
    images on a 1 m orbit the 6 nearest span only 9 degrees). Without: the
    ``n_recent_no_prior`` latest plus every ``loop_stride``-th older image (at most
    ``loop_max``, newest first) for loop closure.
    """
    n = len(priors)
    if n == 0:
        return []
    if uav is not None and uavs is not None:
        if len(uavs) != n:
            raise ValueError(f"select_match_candidates: {len(uavs)} UAV ids for {n} images")
        own = [i for i, u in enumerate(uavs) if u == uav]
    else:
        own = list(range(n))
    if prior_m is None:
        recent = own[max(0, len(own) - n_recent_no_prior):]
        skip = set(recent)
        older = [i for i in range(n) if i not in skip]
        loop = older[::-1][::loop_stride][:loop_max]
        return sorted(set(recent) | set(loop))
    chosen = set(own[max(0, len(own) - n_recent):])
    idx = [i for i, p in enumerate(priors) if p is not None]
    if idx and (n_neighbors > 0 or n_wide > 0):
        pts = np.asarray([priors[i] for i in idx], dtype=float)
        d = np.linalg.norm(pts - np.asarray(prior_m, dtype=float), axis=1)
        for j in np.argsort(d, kind="stable")[: max(n_neighbors, 0)]:
            chosen.add(idx[int(j)])
        if n_wide > 0:
            far = np.abs(d - wide_distance_m) + np.where(d < 0.5 * wide_distance_m, np.inf, 0.0)
            added = 0
            for j in np.argsort(far, kind="stable"):
                if added >= n_wide or not np.isfinite(far[j]):
                    break
                if idx[int(j)] not in chosen:
                    chosen.add(idx[int(j)])
                    added += 1
    return sorted(chosen)
