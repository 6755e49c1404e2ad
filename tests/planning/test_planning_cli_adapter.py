"""``n3dr plan`` (JSON shape, determinism, one-line errors), PLY/camera loading and the async adapter."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import numpy as np
import pytest

from n3dr.cli import main
from n3dr.errors import InputError
from n3dr.planning import synthetic as syn
from n3dr.planning.adapter import CoverageManager, sfm_update
from n3dr.planning.assignment import UavState
from n3dr.planning.io import load_cameras, load_cloud, save_cloud
from n3dr.planning.policies import opposing_starts

ARGS = ["--regions", "4", "--center", "0,0,0", "--radius", "1", "--altitude", "1", "--tau", "100"]


@pytest.fixture
def partial_ply(tmp_path, cylinder):
    pts, nrm = cylinder
    p, _ = syn.remove_sector(pts, nrm, (0, 0, 0), np.pi, 1.5 * np.pi)  # region 2 missing
    path = tmp_path / "points.ply"
    save_cloud(path, np.concatenate([p, syn.clutter(300, 30)]))
    return path


def test_plan_json_shape_and_determinism_across_processes(partial_ply):
    cmd = [sys.executable, "-m", "n3dr", "plan", "--cloud", str(partial_ply), *ARGS, "--uav-positions", "1,0,1;-1,0,1.1", "--json"]
    outs = [subprocess.run(cmd, capture_output=True, text=True, timeout=120) for _ in range(2)]
    assert all(o.returncode == 0 for o in outs), outs[0].stderr
    assert outs[0].stdout == outs[1].stdout  # byte-identical
    obj = json.loads(outs[0].stdout)
    assert set(obj) == {"regions", "terminate", "waypoints"}
    assert [set(r) for r in obj["regions"]] == [{"index", "score", "center"}] * 4
    assert [set(w) for w in obj["waypoints"]] == [{"uav", "region", "position", "yaw_rad"}] * 2
    assert obj["terminate"] is False
    assert 2 in [w["region"] for w in obj["waypoints"]]  # the missing region is taken
    assert [r["index"] for r in obj["regions"]] == [0, 1, 2, 3]
    assert min(obj["regions"], key=lambda r: r["score"])["index"] == 2


def test_plan_table_and_policy_flag(partial_ply, capsys):
    assert main(["plan", "--cloud", str(partial_ply), *ARGS]) == 0
    out = capsys.readouterr().out
    assert "not covered" in out and "→ uav" in out and "S_k" in out
    assert main(["plan", "--cloud", str(partial_ply), *ARGS, "--policy", "gain", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert all(0.0 <= r["score"] <= 1.0 for r in obj["regions"])


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--regions", "0"], "mission.regions"),
        (["--center", "1,2"], "--center"),
        (["--policy", "best"], "planning.policy"),
        (["--tau", "-3"], "mission.tau_coverage"),
        (["--uav-positions", "1,0,1;2,0,1;3,0,1"], "--uav-positions"),
        (["--radius", "3"], "geofence"),
    ],
)
def test_plan_bad_flags_are_one_line_errors(partial_ply, capsys, extra, message):
    assert main(["plan", "--cloud", str(partial_ply), *ARGS, *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and message in err and "\n" not in err


def test_unreadable_inputs(tmp_path, capsys):
    bad = tmp_path / "x.ply"
    bad.write_text("not a point cloud at all")
    with pytest.raises(InputError):
        load_cloud(bad)
    assert main(["plan", "--cloud", str(tmp_path / "missing.ply")]) == 2
    assert "does not exist" in capsys.readouterr().err
    cams = tmp_path / "cams.json"
    cams.write_text(json.dumps({"cameras": [{"center_m": [1, 2, 3]}, {"T_world_cam": np.eye(4).tolist()}, {"qvec": [1, 0, 0, 0], "tvec": [0, 0, -2]}]}))
    assert load_cameras(cams).tolist() == [[1, 2, 3], [0, 0, 0], [0, 0, 2]]  # -R^T t for R = I
    cams.write_text("[{}]")
    with pytest.raises(InputError, match="entry 0"):
        load_cameras(cams)


def test_a_cloud_without_points_is_empty_and_silent(tmp_path, capfd):
    # the first merges of a mission write a points.ply with no vertices yet: an empty cloud, and
    # no open3d warning on the operator's screen
    ply = tmp_path / "points.ply"
    ply.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty double x\n"
                    b"property double y\nproperty double z\nend_header\n")
    pts, nrm = load_cloud(ply)
    assert pts.shape == (0, 3) and nrm is None
    out, err = capfd.readouterr()
    assert "PLY" not in out + err


def test_ply_round_trip_keeps_normals(tmp_path, cylinder):
    pts, nrm = cylinder
    save_cloud(tmp_path / "a.ply", pts, nrm)
    p, n = load_cloud(tmp_path / "a.ply")
    assert np.allclose(p, pts) and n is not None and np.allclose(n, nrm)


async def test_adapter_plans_on_the_latest_cloud_and_records(make_settings, cylinder, tmp_path):
    pts, nrm = cylinder
    s = make_settings(mission__regions=4)
    records: list[dict] = []
    mgr = CoverageManager(s, record=records.append, timeout_s=30.0)
    for st in opposing_starts(s.geom, 2):
        mgr.update_uav(st)
    it_dir = tmp_path / "sfm" / "3"
    it_dir.mkdir(parents=True)
    p, _ = syn.remove_sector(pts, nrm, (0, 0, 0), 0.0, np.pi / 2)
    save_cloud(it_dir / "points.ply", p)
    mgr.submit(_input(pts[:50], 1))  # an older cloud, never planned on
    mgr.submit(sfm_update(it_dir))  # replaces the unplanned older one
    task = asyncio.create_task(mgr.run())
    d = await mgr.next_decision(timeout_s=30.0)
    assert d.iteration == 3 and not d.terminate and 0 in [wp.region for wp in d.plans]
    assert records[-1]["iteration"] == 3 and records[-1]["policy"] == "algorithm1" and len(records) == 1
    rec = records[-1]
    assert rec["tau"] is None and rec["points"][0] < 50 and rec["min_separation_m"] >= 0.5  # tau auto (default)
    assert rec["taus"][0] > rec["points"][0] and all(t <= p for t, p in zip(rec["taus"][1:], rec["points"][1:], strict=True))
    mgr.update_uav(UavState(0, d.plans[0].position_m, d.plans[0].yaw_rad))
    mgr.submit(_input(pts, 4))  # complete: terminate ends run()
    final = await mgr.next_decision(timeout_s=30.0)
    assert final.terminate
    await asyncio.wait_for(task, 5.0)


def _input(points, iteration):
    from n3dr.planning.coverage import CoverageInput

    return CoverageInput(points, iteration=iteration)


def test_reads_the_near_rt_sfm_output_format(tmp_path, cylinder):
    """points.ply as pycolmap exports it (x, y, z, rgb; no normals) and cameras.json as nearrt writes it."""
    import pycolmap

    pts, _ = cylinder
    rec = pycolmap.Reconstruction()
    for q in pts[:500]:
        rec.add_point3D(q, pycolmap.Track(), np.array([128, 128, 128], dtype=np.uint8))
    d = tmp_path / "sfm" / "12"
    d.mkdir(parents=True)
    rec.export_PLY(str(d / "points.ply"))
    T = np.eye(4)
    T[:3, 3] = [1.0, 0.0, 1.0]
    doc = {"frame": "world", "cameras": [{"name": "a.png", "T_world_cam": T.tolist(), "center_m": [1.0, 0.0, 1.0], "prior_m": None, "uav": 0}]}
    (d / "cameras.json").write_text(json.dumps(doc))
    inp = sfm_update(d)
    assert inp.iteration == 12 and inp.normals is None
    got = inp.points_m[np.lexsort(inp.points_m.T)]  # pycolmap writes its own point order
    want = pts[:500][np.lexsort(pts[:500].T)]
    assert np.allclose(got, want, atol=1e-6)  # float32 in the PLY
    assert inp.camera_centers_m.tolist() == [[1.0, 0.0, 1.0]]
