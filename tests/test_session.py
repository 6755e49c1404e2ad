"""Session folder: journal crash safety, atomic images before records, path escapes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from n3dr.errors import SessionError
from n3dr.geometry import CameraIntrinsics
from n3dr.session import FramePose, JsonlWriter, Session, atomic_write_bytes, read_jsonl

CAM = CameraIntrinsics(324, 244, 183.0, 183.0, 162.0, 122.0)


def test_frames_record_fields_and_image_written_first(tmp_path: Path) -> None:
    s = Session.create(tmp_path, "s1")
    img = (np.arange(244 * 324) % 251).astype(np.uint8).reshape(244, 324)
    rec = s.add_frame(uav=1, image=img, t_capture=1234.5, camera=CAM,
                      pose=FramePose((0.5, -0.2, 1.0), 0.3, "loco"), section=2)
    s.close()
    line = json.loads((s.path / "frames.jsonl").read_text().splitlines()[0])
    assert line["uav"] == 1 and line["file"] == "images/uav1/00000.png"
    assert line["t_capture"] == 1234.5
    assert line["pose"] == {"position_m": [0.5, -0.2, 1.0], "yaw_rad": 0.3, "source": "loco"}
    assert line["camera"]["fx"] == 183.0 and line["section"] == 2
    import cv2

    back = cv2.imread(str(s.resolve(rec.file)), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(back, img)  # PNG is lossless: bytes on disk are the captured image
    frames, problems = Session.open(s.path).read_frames()
    assert problems == [] and frames == [rec]


def test_indices_continue_after_reopen(tmp_path: Path) -> None:
    s = Session.create(tmp_path, "s")
    for _ in range(3):
        s.add_frame(uav=0, encoded=b"\x89PNGfake", t_capture=0.0, camera=CAM, pose=None)
    s.close()
    s2 = Session.open(s.path)
    rec = s2.add_frame(uav=0, encoded=b"x", t_capture=0.0, camera=CAM, pose=None)
    assert rec.file == "images/uav0/00003.png"


def test_nan_pose_is_stored_as_none_not_poison(tmp_path: Path) -> None:
    s = Session.create(tmp_path, "s")
    rec = s.add_frame(uav=0, encoded=b"x", t_capture=0.0, camera=CAM,
                      pose=FramePose((float("nan"), 0.0, 1.0), 0.0, "loco"))
    s.close()
    assert rec.pose is None and rec.extra["pose_invalid"] == "non-finite pose"
    text = (s.path / "frames.jsonl").read_text()
    assert "NaN" not in text
    assert Session.open(s.path).read_frames()[0][0].pose is None


@pytest.mark.parametrize("bad", ["../outside.png", "/etc/passwd", "images/../../x.png", "", "a\x00b"])
def test_path_escape_is_rejected(tmp_path: Path, bad: str) -> None:
    s = Session.create(tmp_path, "s")
    with pytest.raises(SessionError):
        s.resolve(bad)


def test_escaping_and_missing_records_are_reported_not_returned(tmp_path: Path) -> None:
    s = Session.create(tmp_path, "s")
    good = s.add_frame(uav=0, encoded=b"x", t_capture=0.0, camera=CAM, pose=None)
    s.close()
    (tmp_path / "secret.png").write_bytes(b"x")
    evil = good.to_dict() | {"file": "../secret.png"}
    gone = good.to_dict() | {"file": "images/uav0/99999.png"}
    with open(s.path / "frames.jsonl", "a") as f:
        f.write(json.dumps(evil) + "\n" + json.dumps(gone) + "\n" + '{"uav": 0}\n')
    frames, problems = Session.open(s.path).read_frames()
    assert frames == [good]
    assert len(problems) == 3
    assert any("escapes" in p for p in problems)
    assert any("missing" in p for p in problems)
    assert any("malformed" in p for p in problems)


def test_torn_last_line_is_reported_and_writer_resumes_cleanly(tmp_path: Path) -> None:
    p = tmp_path / "j.jsonl"
    with JsonlWriter(p) as w:
        w.append({"event": "a"})
        w.append({"event": "b"})
    with open(p, "ab") as f:
        f.write(b'{"event": "c", "half')  # crash mid-write
    r = read_jsonl(p)
    assert [x["event"] for x in r.records] == ["a", "b"]
    assert r.torn_line == '{"event": "c", "half'
    with JsonlWriter(p) as w:  # reopening terminates the torn line first
        w.append({"event": "d"})
    r = read_jsonl(p)
    assert [x["event"] for x in r.records] == ["a", "b", "d"]
    assert r.torn_line is None and r.bad_lines == [3]


def test_session_create_refuses_non_empty_folder(tmp_path: Path) -> None:
    Session.create(tmp_path, "x").close()
    with pytest.raises(SessionError, match="already exists"):
        Session.create(tmp_path, "x")


def test_open_rejects_non_session(tmp_path: Path) -> None:
    with pytest.raises(SessionError, match="no session folder"):
        Session.open(tmp_path / "missing")
    with pytest.raises(SessionError, match="not an n3dr session"):
        Session.open(tmp_path)


def test_atomic_write_leaves_old_or_new_never_partial(tmp_path: Path) -> None:
    p = tmp_path / "f.bin"
    atomic_write_bytes(p, b"old")
    atomic_write_bytes(p, b"new" * 1000)
    assert p.read_bytes() == b"new" * 1000
    assert [q.name for q in tmp_path.iterdir()] == ["f.bin"]  # no temp files left


WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from n3dr.session import Session, FramePose
    from n3dr.geometry import CameraIntrinsics
    s = Session.create(sys.argv[1], "crash")
    cam = CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    img = np.zeros((48, 64), np.uint8)
    i = 0
    while True:
        s.add_frame(uav=i % 2, image=img, t_capture=time.time(), camera=cam,
                    pose=FramePose((i * 0.01, 0.0, 1.0), 0.0, "sim"))
        s.journal_event("frame", n=i)
        # Report progress only after the fsync of both records has returned.
        print(i, flush=True)
        i += 1
    """
)


def test_kill_9_writer_mid_stream_loses_nothing_fsynced(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True, env=env)
    acked = -1
    t0 = time.monotonic()
    assert proc.stdout is not None
    while acked < 40 and time.monotonic() - t0 < 60:
        line = proc.stdout.readline()
        if not line:
            break
        acked = int(line)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert acked >= 40, "writer did not make progress"
    s = Session.open(tmp_path / "crash")
    frames, problems = s.read_frames()
    # Everything acknowledged (fsynced) before the kill is there; at most one more record
    # may have landed between the last ack and the kill.
    assert len(frames) >= acked + 1
    assert all(len(p) < 200 for p in problems)
    for rec in frames:
        assert s.resolve(rec.file).exists()  # never a record without its image
    events = [r["n"] for r in s.read_journal().records if r["event"] == "frame"]
    assert events[: acked + 1] == list(range(acked + 1))
