"""fuse_session on simulated sessions: every image posed, unregistered images within the noise, torn tails."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fusion_helpers import copy_session

from n3dr.fusion.fuse import centre_errors, fuse_session, read_truth_frames
from n3dr.fusion.sim3 import FusionError
from n3dr.session import Session


def test_every_image_gets_an_aligned_sfm_pose(optitrack_session):
    r = fuse_session(optitrack_session)
    assert r.n_taken == 40 and len(r.frames) == 40 and r.sfm_source == "nearrt"
    # the near-RT SfM of a sparse 40-image orbit (18 deg apart) registers all; under load it has
    # mis-placed a few, which then take the UAV pose (outliers): either way every image is posed
    assert r.n_registered >= 36 and sum(f.source == "sfm" for f in r.frames) >= 36
    assert all(f.source == "sfm" or f.outlier or not f.registered for f in r.frames)
    e = centre_errors(r, read_truth_frames(optitrack_session))
    # OptiTrack noise 0.3 mm: fused centres well inside the 1 cm goal
    assert len(e) == 40 and np.sqrt(np.mean(e**2)) < 0.005, e
    assert set(r.residuals_per_uav) == {0, 1} and all(v["rmse_inliers_m"] < 0.005 for v in r.residuals_per_uav.values())
    assert r.mount.source == "estimated" and r.mount.consistent
    np.testing.assert_allclose(r.object_center_m, [0, 0, 1.0], atol=1e-9)  # orbit.json: the measured object


def _model_without(session, names, out):
    """The session's near-RT model with ``names`` de-registered (as if SfM had not registered them)."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(session / "sfm" / "final" / "model"))
    for n in names:
        rec.deregister_frame(rec.find_image_with_name(n).frame_id)
    out.mkdir(parents=True)
    rec.write(str(out))
    return out


def test_unregistered_images_get_the_uav_pose_within_the_noise(optitrack_session, tmp_path):
    drop = ["uav0/00003.png", "uav1/00007.png", "uav1/00008.png"]
    model = _model_without(optitrack_session, drop, tmp_path / "model")
    truth = read_truth_frames(optitrack_session)
    r = fuse_session(optitrack_session, model_dir=model)
    by_file = {f.file: f for f in r.frames}
    assert len(r.frames) == 40
    for n in drop:
        f = by_file["images/" + n]
        assert f.source == "uav" and not f.registered
        # position noise 0.3 mm + the estimated mount: within a few mm of the true centre and 0.5 deg in rotation
        assert np.linalg.norm(f.T_world_cam[:3, 3] - truth[f.file][:3, 3]) < 0.005
        Rd = f.T_world_cam[:3, :3].T @ truth[f.file][:3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(Rd) - 1) / 2, -1, 1))) < 0.5
    # pose sources: sfm leaves them out, uav uses the UAV pose for every image
    rs = fuse_session(optitrack_session, model_dir=model, pose_source="sfm")
    assert len(rs.frames) == 37 and {d["file"] for d in rs.skipped} == {"images/" + n for n in drop}
    ru = fuse_session(optitrack_session, model_dir=model, pose_source="uav")
    assert len(ru.frames) == 40 and {f.source for f in ru.frames} == {"uav"}


def test_torn_journal_and_frames_tail_still_fuse(optitrack_session, tmp_path):
    s = copy_session(optitrack_session, tmp_path / "cut")
    with open(s / "journal.jsonl", "a") as f:
        f.write('{"t": 1800000100.0, "event": "fra')  # killed mid-append
    with open(s / "frames.jsonl", "a") as f:
        f.write('{"uav": 0, "index": 99, "file": "images/uav0/000')
    r = fuse_session(s)
    assert len(r.frames) == 40
    assert any("journal.jsonl: torn" in p for p in r.problems) and any("frames.jsonl: torn" in p for p in r.problems)


def test_unreadable_images_are_left_out_and_none_usable_is_refused(optitrack_session, tmp_path):
    s = copy_session(optitrack_session, tmp_path / "bad")
    recs, _ = Session.open(s).read_frames()
    (s / recs[0].file).write_bytes(b"not a png")
    r = fuse_session(s)
    assert len(r.frames) == 39 and r.skipped == [{"file": recs[0].file, "reason": "image does not decode"}]
    for rec in recs:
        (s / rec.file).write_bytes(b"")
    with pytest.raises(FusionError, match="no usable images"):
        fuse_session(s)


def test_missing_object_information_is_refused_by_name(optitrack_session, tmp_path):
    s = copy_session(optitrack_session, tmp_path / "noorbit", with_sfm=False)
    (s / "orbit.json").unlink()
    from n3dr.fusion.fuse import object_box

    with pytest.raises(FusionError, match="no orbit.json"):
        object_box(Session.open(s), None)
    # with a cloud, the object's cluster in it takes over
    half = np.array([0.12, 0.06, 0.1])
    pts = np.random.default_rng(0).uniform(-half, half, (800, 3)) + [0.0, 0.0, 1.0]  # a box-shaped object
    c, r, bbox, src = object_box(Session.open(s), pts)
    assert src == "sparse cloud cluster" and np.linalg.norm(c - [0, 0, 1]) < 0.01
    # its trimmed extent: the bounding radius within 10 % of the box's half diagonal
    assert abs(r - np.linalg.norm(half)) < 0.1 * np.linalg.norm(half)
    json.dumps(bbox.tolist())


def test_the_measured_box_follows_a_biased_fused_frame(optitrack_session, tmp_path):
    """Loco's bias moves the fused frame by centimetres: the orbit's measured box is re-centred on the
    aligned sparse cloud (else the NeRF's crop cuts the object); an unbiased cloud keeps it."""
    from n3dr.fusion.fuse import object_box
    from n3dr.planning.orbit import read_orbit_plan

    s = copy_session(optitrack_session, tmp_path / "bias", with_sfm=False)
    c0, half = read_orbit_plan(s / "orbit.json").object_box_m()
    rng = np.random.default_rng(3)
    u = rng.uniform(-1, 1, (1200, 3)) * half
    face = rng.integers(0, 4, 1200)  # the four side faces a level orbit sees
    u[face < 2, 0] = np.where(face[face < 2] == 0, -1, 1) * half[0]
    u[face >= 2, 1] = np.where(face[face >= 2] == 2, -1, 1) * half[1]
    surface = c0 + u + rng.normal(0, 0.0015, u.shape)
    bias = np.array([-0.055, 0.041, 0.021])  # the mean of two UAVs' Loco biases, docs/fusion.md
    c, _, bbox, src = object_box(Session.open(s), surface + bias)
    assert "re-centred" in src and np.abs(c - (c0 + bias)).max() < 0.003, (c, src)
    np.testing.assert_allclose(bbox[1] - bbox[0], 2 * half)  # the operator's size is kept
    c, _, _, src = object_box(Session.open(s), surface)
    assert src == "orbit.json (config)" and np.array_equal(c, c0)


def test_outliers_keep_the_track_that_did_not_jump(optitrack_session, tmp_path):
    """A positioning glitch keeps the SfM pose; an SfM mis-registration takes the UAV pose."""
    import pycolmap

    s = copy_session(optitrack_session, tmp_path / "glitch", with_sfm=True)
    lines = (s / "frames.jsonl").read_text().splitlines()
    recs = [json.loads(x) for x in lines]
    glitch = 10  # a UWB multipath spike: this frame's reported position 0.4 m off
    recs[glitch]["pose"]["position_m"][0] += 0.4
    (s / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    rec = pycolmap.Reconstruction(str(s / "sfm" / "final" / "model"))
    bad = rec.find_image_with_name(recs[20]["file"].removeprefix("images/"))  # SfM put this camera 0.4 m off
    M = bad.cam_from_world().matrix()
    M[:, 3] -= M[:, :3] @ np.array([0.0, 0.4, 0.0])
    rec.frame(bad.frame_id).rig_from_world = pycolmap.Rigid3d(M)
    model = tmp_path / "model"
    model.mkdir()
    rec.write(str(model))
    truth = read_truth_frames(s)
    r = fuse_session(s, model_dir=model)
    by = {f.file: f for f in r.frames}
    g, b = by[recs[glitch]["file"]], by[recs[20]["file"]]
    assert g.outlier and g.source == "sfm" and np.linalg.norm(g.T_world_cam[:3, 3] - truth[g.file][:3, 3]) < 0.005
    assert b.outlier and b.source == "uav" and np.linalg.norm(b.T_world_cam[:3, 3] - truth[b.file][:3, 3]) < 0.005


def test_daemon_merge_model_is_reused_with_a_global_ba(optitrack_session, tmp_path):
    """The daemon's merges name images relative to the session (images/uav0/...) and had no final BA."""
    import shutil

    import pycolmap

    s = copy_session(optitrack_session, tmp_path / "daemon", with_sfm=False)
    rec = pycolmap.Reconstruction(str(optitrack_session / "sfm" / "final" / "model"))
    for iid in rec.reg_image_ids():
        rec.image(iid).name = "images/" + rec.image(iid).name
    merge = s / "sfm" / "7"
    (merge / "model").mkdir(parents=True)
    rec.write(str(merge / "model"))
    cams = json.loads((optitrack_session / "sfm" / "final" / "cameras.json").read_text())
    for c in cams["cameras"]:
        c["name"] = "images/" + c["name"]
    (merge / "cameras.json").write_text(json.dumps(cams))
    logs: list[str] = []
    r = fuse_session(s, log=logs.append)
    assert r.sfm_source == "nearrt" and any("global BA of the near-RT model" in m for m in logs)
    assert len(r.frames) == 40 and sum(f.source == "sfm" for f in r.frames) >= 36
    e = centre_errors(r, read_truth_frames(s))
    assert np.sqrt(np.mean(e**2)) < 0.005
    shutil.rmtree(s / "nerf")


def test_fuse_frames_is_fuse_session_and_fuses_any_subset(optitrack_session):
    """fuse_session is fuse_frames on every usable frame; a chosen subset with its own model gets a pose per image."""
    import pycolmap

    from n3dr.fusion.fuse import configured_mount, fuse_frames, usable_frames
    from n3dr.fusion.sfm import image_key

    session = Session.open(optitrack_session)
    recs, _, _ = usable_frames(session)
    keys = [image_key(session, r.file) for r in recs]
    rec = pycolmap.Reconstruction(str(optitrack_session / "sfm" / "final" / "model"))
    mount0 = configured_mount(session)
    full = fuse_session(optitrack_session)
    fp = fuse_frames(recs, keys, rec, mount0=mount0)
    assert [f.file for f in fp.frames] == [f.file for f in full.frames]
    for a, b in zip(fp.frames, full.frames, strict=True):
        assert a.source == b.source and a.registered == b.registered
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-9)
    np.testing.assert_allclose(fp.sim3.matrix(), full.sim3.matrix(), atol=1e-12)

    # a cell of an experiment: every other image, and a model of its own that lacks three of them
    sub = list(range(0, len(recs), 2))
    drop = [keys[i] for i in sub[3:6]]
    for n in drop:
        rec.deregister_frame(rec.find_image_with_name(n).frame_id)
    truth = read_truth_frames(optitrack_session)
    fp = fuse_frames([recs[i] for i in sub], [keys[i] for i in sub], rec, mount0=mount0)
    assert [f.file for f in fp.frames] == [recs[i].file for i in sub]
    by = {f.file: f for f in fp.frames}
    assert {f.file for f in fp.frames if not f.registered} == {"images/" + n for n in drop}
    assert all(by["images/" + n].source == "uav" for n in drop)
    assert fp.counts()["uav"] == 3 and fp.counts()["skipped"] == 0
    e = np.array([np.linalg.norm(f.T_world_cam[:3, 3] - truth[f.file][:3, 3]) for f in fp.frames])
    assert e.max() < 0.005, e  # OptiTrack noise 0.3 mm: every pose, SfM or UAV, within 5 mm
    fs = fuse_frames([recs[i] for i in sub], [keys[i] for i in sub], rec, mount0=mount0, pose_source="sfm")
    assert len(fs.frames) == len(sub) - 3 and {d["file"] for d in fs.skipped} == {"images/" + n for n in drop}
    with pytest.raises(FusionError, match="cell: SfM registered no image"):
        fuse_frames([recs[i] for i in sub], [keys[i] for i in sub], None, mount0=mount0, pose_source="sfm", name="cell")
