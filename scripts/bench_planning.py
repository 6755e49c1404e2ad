#!/usr/bin/env python
"""SYNTHETIC closed-loop comparison of the viewpoint policies: coverage vs images and metres flown.

Nothing here is real data. A 0.15 m x 0.4 m cylinder with a flat top (6000 surface points with
exact normals) stands at the orbit centre; two UAVs start at opposing points of a 1 m orbit.
The loop, per policy and scenario:

1. the UAVs fly the planner's paths (speed and yaw-rate limits of the config) and capture one
   image per ``--capture-interval-s`` of flight, transit and slow orbit alike;
2. after each arrival they slow-orbit for ``--wait-s`` (the near-RT SfM merge), capturing;
3. a crude SfM stand-in (:func:`n3dr.planning.synthetic.observed_points`: a surface point is
   triangulated when ≥ 2 cameras face it within 70° and their rays spread ≥ 4°) turns the
   cameras into a sparse cloud, plus 2 mm noise, floaters and far floor clutter;
4. the planner decides again, until it terminates or the image budget is spent.

The object is textured unevenly: on one side (random azimuth) a point needs up to 9 views
to be triangulated, on the other 3 — so a uniform orbit wastes images where coverage is done.

Reported per policy (mean over scenarios), in two modes: *own stop* — the policy's own
termination rule (algorithm1's τ calibrated to 85 % of the S_k of a complete scan of this
object, gain's 90 % of direction bins, static's one lap): completeness (fraction of the
object's surface points triangulated), worst-region completeness, images and metres used;
*to budget* — termination disabled: completeness at fixed image counts, images needed to
reach 95 % completeness, metres flown. The baseline is the static orbit in the same run.

    .venv/bin/python scripts/bench_planning.py [--json PATH] [--budget 120] [--seeds 3]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from n3dr.config import load_config
from n3dr.planning import synthetic as syn
from n3dr.planning.assignment import UavState
from n3dr.planning.coverage import CoverageInput, region_of_azimuth
from n3dr.planning.policies import decide, opposing_starts, settings_from_config
from n3dr.planning.waypoints import Trajectory, sample_trajectory


def _capture_along(traj, settings, centroid, t_from: float, duration_s: float, interval_s: float, phase_s: float):
    """Camera centres (k, 3) captured every ``interval_s`` over [t_from, t_from + duration_s)."""
    first = (interval_s - phase_s) % interval_s
    times = t_from + np.arange(first, duration_s, interval_s)
    if len(times) == 0:
        return np.zeros((0, 3))
    pos, _ = sample_trajectory(traj, times, settings.geom, centroid, settings.limits)
    return pos


OBSERVE = {"max_incidence_deg": 65.0, "min_spread_deg": 6.0}


def calibrated_tau(regions: int, seed: int, fraction: float) -> int:
    """τ = ``fraction`` of the smallest S_k that a complete scan of the benchmark object gives."""
    cfg = load_config(overrides={"mission.regions": regions})
    s = settings_from_config(cfg)
    surf, _ = syn.object_surface(6000, seed=seed)
    d = decide(CoverageInput(surf), opposing_starts(s.geom, 1), s)
    return max(1, int(fraction * min(r.points for r in d.regions)))


def run_episode(policy: str, regions: int, seed: int, budget: int, capture_interval_s: float, wait_s: float, tau: int, *, until_budget: bool = False, poor_views: int = 9) -> dict:
    """One closed loop. ``until_budget``: never terminate (τ unreachable), to trace coverage vs images."""
    over = {"mission.regions": regions, "planning.policy": policy, "mission.tau_coverage": 10**9 if until_budget else tau}
    if until_budget:
        over.update({"planning.gain_terminate_fraction": 1.0, "planning.static_laps": 20.0})
    s = settings_from_config(load_config(overrides=over))
    surf, nrm = syn.object_surface(6000, seed=seed)
    rng = np.random.default_rng(100 + seed)
    start_az = rng.uniform(0, 2 * np.pi)
    need = syn.texture_min_views(surf, (0, 0, 0), rng.uniform(0, 2 * np.pi), worst=poor_views)
    observe = {**OBSERVE, "min_views": need}
    states = opposing_starts(s.geom, 2, first_azimuth_rad=start_az)
    centroid = np.array([0.0, 0.0, 0.2])
    # initial slow orbit at the start positions (first images before any cloud exists)
    cams: list[np.ndarray] = []
    for st in states:
        a = np.arctan2(st.position_m[1], st.position_m[0])
        for da in np.linspace(-0.25, 0.25, max(2, int(wait_s / capture_interval_s))):
            cams.append(s.geom.orbit_point(a + da, st.position_m[2]))
    flown_m = 0.0
    curve: list[tuple[int, float, float]] = []  # (images, metres, completeness)
    steps = 0
    terminated = False
    while len(cams) < budget:
        cam_arr = np.array(cams)
        seen = syn.observed_points(surf, nrm, cam_arr, **observe)
        completeness = float(seen.mean())
        curve.append((len(cams), flown_m, completeness))
        junk = syn.clutter(100, 15, seed=seed * 1000 + steps)
        cloud = np.concatenate([surf[seen] + rng.normal(0, 0.002, (int(seen.sum()), 3)), junk])
        d = decide(CoverageInput(cloud, camera_centers_m=cam_arr), states, s, static_steps_done=steps)
        steps += 1
        if d.terminate:
            terminated = True
            break
        new_states = []
        for plan, st in zip(d.plans, states, strict=True):
            hold_az = float(s.geom.region_center_azimuth(plan.region))
            amp = 0.0
            if plan.slow_orbit:
                offs = [np.arctan2(w.position_m[1], w.position_m[0]) - hold_az for w in plan.slow_orbit]
                amp = float(np.max(np.abs((np.array(offs) + np.pi) % (2 * np.pi) - np.pi)))
            tr = Trajectory(st.position_m, st.yaw_rad, plan.path, 0.0, hold_az, plan.position_m[2], amp)
            total = tr.duration_s + wait_s
            cams.extend(_capture_along(tr, s, centroid, 0.0, total, capture_interval_s, 0.0))
            # metres: the transit plus the slow orbit flown while waiting (sampled)
            t = np.linspace(0.0, total, max(2, int(total / 0.05)))
            pos, yaw = sample_trajectory(tr, t, s.geom, centroid, s.limits)
            flown_m += float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum())
            new_states.append(UavState(st.uav, tuple(map(float, pos[-1])), float(yaw[-1])))
        states = new_states
    cams = cams[:budget]
    cam_arr = np.array(cams)
    seen = syn.observed_points(surf, nrm, cam_arr, **observe)
    curve.append((len(cams), flown_m, float(seen.mean())))
    reg = region_of_azimuth(np.arctan2(surf[:, 1], surf[:, 0]), regions)
    worst = min(float(seen[reg == k].mean()) for k in range(regions))
    return {"curve": curve, "completeness": float(seen.mean()), "worst_region": worst, "images": len(cams), "metres": flown_m, "terminated": terminated, "decisions": steps}


def at_images(curve, n: int) -> float:
    """Completeness with the first ``n`` images (last curve point with ≤ n images)."""
    vals = [c for i, _, c in curve if i <= n]
    return vals[-1] if vals else 0.0


def images_to(curve, target: float) -> float | None:
    for i, _, c in curve:
        if c >= target:
            return i
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    ap.add_argument("--budget", type=int, default=120, help="image budget per episode (both UAVs)")
    ap.add_argument("--seeds", type=int, default=3, help="scenarios per region count")
    ap.add_argument("--regions", default="4,8", help="region counts to run")
    ap.add_argument("--capture-interval-s", type=float, default=1.0, help="one image per this much flight time per UAV")
    ap.add_argument("--wait-s", type=float, default=4.0, help="slow-orbit time per decision (SfM merge)")
    ap.add_argument("--poor-views", type=int, default=9, help="views a point on the texture-poor side needs (3 on the textured side)")
    ap.add_argument("--tau-fraction", type=float, default=0.85, help="algorithm1's τ as a fraction of the S_k of a complete scan")
    args = ap.parse_args(argv)
    regions = [int(r) for r in args.regions.split(",")]
    t0 = time.time()
    out: dict = {"synthetic": True, "poor_views": args.poor_views, "budget": args.budget, "regions": regions, "seeds": args.seeds, "policies": {}}
    print(f"SYNTHETIC closed-loop planning benchmark: budget {args.budget} images, R in {regions}, {args.seeds} seeds each")
    checkpoints = [40, 60, 80, 100]
    taus = {(r, seed): calibrated_tau(r, seed, args.tau_fraction) for r in regions for seed in range(args.seeds)}
    out["tau"] = {f"R{r}_seed{seed}": t for (r, seed), t in taus.items()}
    print(f"  algorithm1 τ = {args.tau_fraction:.2f} x S_k of a complete scan: {sorted(set(taus.values()))}")
    runs = [(r, seed) for r in regions for seed in range(args.seeds)]
    episodes: dict[str, tuple[list, list]] = {}
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), transient=True) as bar:
        task = bar.add_task("episodes", total=3 * 2 * len(runs))
        for policy in ("static", "algorithm1", "gain"):
            stop, full = [], []
            for r, seed in runs:
                stop.append(run_episode(policy, r, seed, args.budget, args.capture_interval_s, args.wait_s, taus[(r, seed)], poor_views=args.poor_views))
                bar.advance(task)
                full.append(run_episode(policy, r, seed, args.budget, args.capture_interval_s, args.wait_s, taus[(r, seed)], until_budget=True, poor_views=args.poor_views))
                bar.advance(task)
            episodes[policy] = (stop, full)
    for policy, (stop, full) in episodes.items():
        reach = [images_to(e["curve"], 0.95) for e in full]
        row = {
            "stop_completeness": float(np.mean([e["completeness"] for e in stop])),
            "stop_worst_region": float(np.mean([e["worst_region"] for e in stop])),
            "stop_images": float(np.mean([e["images"] for e in stop])),
            "stop_metres": float(np.mean([e["metres"] for e in stop])),
            "terminated": int(sum(e["terminated"] for e in stop)),
            "episodes": len(runs),
            "images_to_95": float(np.mean([r if r is not None else args.budget for r in reach])),
            "reached_95": int(sum(r is not None for r in reach)),
            "completeness_at": {str(n): float(np.mean([at_images(e["curve"], n) for e in full])) for n in checkpoints},
            "budget_completeness": float(np.mean([e["completeness"] for e in full])),
            "budget_worst_region": float(np.mean([e["worst_region"] for e in full])),
            "budget_metres": float(np.mean([e["metres"] for e in full])),
        }
        out["policies"][policy] = row
        at = "  ".join(f"@{n}:{row['completeness_at'][str(n)]:.3f}" for n in checkpoints)
        print(
            f"  {policy:10s} own stop: completeness {row['stop_completeness']:.3f} worst {row['stop_worst_region']:.3f} "
            f"images {row['stop_images']:.0f} metres {row['stop_metres']:.1f} (stopped {row['terminated']}/{row['episodes']})\n"
            f"  {'':10s} to budget: {at}  final {row['budget_completeness']:.3f} worst {row['budget_worst_region']:.3f} "
            f"metres {row['budget_metres']:.1f}  images→95% {row['images_to_95']:.0f} ({row['reached_95']}/{row['episodes']} reached)"
        )
    base = out["policies"]["static"]
    for p in ("algorithm1", "gain"):
        r = out["policies"][p]
        ratio = r["images_to_95"] / base["images_to_95"]
        out["policies"][p]["images_to_95_vs_static"] = ratio
        print(f"  {p} vs static: images to 95 % completeness {ratio:.2f}x; completeness @60 images {r['completeness_at']['60'] - base['completeness_at']['60']:+.3f}")
    out["elapsed_s"] = time.time() - t0
    print(f"  ({out['elapsed_s']:.1f} s)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
