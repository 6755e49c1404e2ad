"""The session folder: the contract between ``n3dr fly`` and ``n3dr reconstruct``.

Layout (see docs/architecture.md)::

    sessions/<id>/
      config.json        resolved config the mission ran with
      journal.jsonl      append-only events (fsync at each event boundary)
      frames.jsonl       one record per image (written *after* the image is on disk)
      images/uav<k>/<n>.png
      sfm/<iteration>/   near-RT SfM models
      coverage.jsonl     planner updates
      nerf/              NeRF runs and exports
      truth/             virtual-lab ground truth (simulated sessions only)

Crash safety: every write is either an atomic replace (temp file + fsync + rename) or an
append of one whole JSON line followed by fsync. A reader tolerates a torn last line
(a crash mid-append), reports it, and never loses what was fsynced before it. Paths read
from records are resolved with :meth:`Session.resolve` and can never escape the folder.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from n3dr.errors import SessionError
from n3dr.geometry import CameraIntrinsics

PoseSource = Literal["loco", "optitrack", "sim", "sfm", "none"]


# ----------------------------------------------------------------------------- files


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def atomic_write_image(path: Path, image: np.ndarray) -> None:
    """Encode ``image`` (H, W) or (H, W, 3) uint8 (BGR, OpenCV order) by the path's suffix and write atomically."""
    import cv2

    ok, buf = cv2.imencode(Path(path).suffix or ".png", image)
    if not ok:
        raise SessionError(f"could not encode image for {path}")
    atomic_write_bytes(path, buf.tobytes())


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "model_dump"):
        return o.model_dump(mode="json")
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _dumps_line(record: dict[str, Any]) -> str:
    line = json.dumps(record, default=_json_default, allow_nan=False, separators=(",", ":"))
    return line + "\n"


@dataclass
class JsonlRead:
    """What :func:`read_jsonl` recovered from a JSON-lines file."""

    records: list[dict[str, Any]]
    torn_line: str | None = None
    """The unparseable tail left by a crash mid-write, if any."""
    bad_lines: list[int] = field(default_factory=list)
    """1-based numbers of corrupt lines before the end (should never happen; reported, skipped)."""


def read_jsonl(path: Path) -> JsonlRead:
    """Read every complete JSON object line of ``path``.

    A last line without a newline or that does not parse is the torn tail of a crash; it
    is returned in ``torn_line`` and not raised. A missing file reads as empty.
    """
    path = Path(path)
    if not path.exists():
        return JsonlRead([])
    data = path.read_bytes()
    out = JsonlRead([])
    lines = data.split(b"\n")
    # After split, the last element is b"" when the file ends with a newline; otherwise it
    # is an unterminated tail: kept if it parses (the writer died before the newline
    # only), else reported as the torn line of a crash.
    for i, raw in enumerate(lines):
        is_tail = i == len(lines) - 1
        if is_tail and raw == b"":
            break
        try:
            obj = json.loads(raw.decode("utf-8"))
            if not isinstance(obj, dict):
                raise ValueError("not an object")
        except (ValueError, UnicodeDecodeError):
            if is_tail:
                out.torn_line = raw.decode("utf-8", errors="replace")
            elif raw.strip():
                out.bad_lines.append(i + 1)
            continue
        out.records.append(obj)
    return out


class JsonlWriter:
    """Append-only JSON-lines file; each append is one ``write`` of a whole line + fsync.

    Thread-safe. If the file ends in a torn line (a crash), a newline is added first so
    the next record starts clean.
    """

    def __init__(self, path: Path, *, fsync: bool = True) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fsync = fsync
        self._lock = threading.Lock()
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        size = os.fstat(self._fd).st_size
        if size:
            with open(self.path, "rb") as f:
                f.seek(size - 1)
                if f.read(1) != b"\n":
                    os.write(self._fd, b"\n")

    def append(self, record: dict[str, Any]) -> None:
        data = _dumps_line(record).encode("utf-8")
        with self._lock:
            if self._fd < 0:
                raise SessionError(f"{self.path} is closed")
            os.write(self._fd, data)
            if self._fsync:
                os.fsync(self._fd)

    def close(self) -> None:
        with self._lock:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------- records


@dataclass(frozen=True)
class FramePose:
    """Where the UAV was when a frame was captured (world frame, metres, radians)."""

    position_m: tuple[float, float, float]
    yaw_rad: float
    source: PoseSource
    quat_xyzw: tuple[float, float, float, float] | None = None
    """Full body attitude when known; ``None`` means level flight at ``yaw_rad``."""

    def is_finite(self) -> bool:
        vals = [*self.position_m, self.yaw_rad, *(self.quat_xyzw or ())]
        return all(math.isfinite(v) for v in vals)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "position_m": [float(v) for v in self.position_m],
            "yaw_rad": float(self.yaw_rad),
            "source": self.source,
        }
        if self.quat_xyzw is not None:
            d["quat_xyzw"] = [float(v) for v in self.quat_xyzw]
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> FramePose:
        try:
            pos = tuple(float(v) for v in d["position_m"])
            if len(pos) != 3:
                raise ValueError("position_m must have 3 values")
            q = d.get("quat_xyzw")
            return FramePose(
                position_m=pos,  # type: ignore[arg-type]
                yaw_rad=float(d["yaw_rad"]),
                source=d.get("source", "none"),
                quat_xyzw=tuple(float(v) for v in q) if q is not None else None,  # type: ignore[arg-type]
            )
        except (KeyError, TypeError, ValueError) as e:
            raise SessionError(f"malformed pose record {d!r}: {e}") from None


@dataclass(frozen=True)
class FrameRecord:
    """One line of ``frames.jsonl``."""

    uav: int
    index: int
    file: str
    """Path relative to the session folder, POSIX separators."""
    t_capture: float
    """Wall-clock capture time, seconds since the epoch."""
    camera: CameraIntrinsics
    pose: FramePose | None
    section: int | None = None
    """Angular section / region the UAV was flying in, when the planner knows it."""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "uav": self.uav,
            "index": self.index,
            "file": self.file,
            "t_capture": self.t_capture,
            "camera": self.camera.to_dict(),
            "pose": self.pose.to_dict() if self.pose is not None else None,
        }
        if self.pose is not None:
            d["yaw_rad"] = self.pose.yaw_rad
        if self.section is not None:
            d["section"] = self.section
        d.update(self.extra)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> FrameRecord:
        known = {"uav", "index", "file", "t_capture", "camera", "pose", "yaw_rad", "section"}
        try:
            return FrameRecord(
                uav=int(d["uav"]),
                index=int(d.get("index", -1)),
                file=str(d["file"]),
                t_capture=float(d["t_capture"]),
                camera=CameraIntrinsics.from_dict(d["camera"]),
                pose=FramePose.from_dict(d["pose"]) if d.get("pose") else None,
                section=int(d["section"]) if d.get("section") is not None else None,
                extra={k: v for k, v in d.items() if k not in known},
            )
        except (KeyError, TypeError, ValueError) as e:
            raise SessionError(f"malformed frame record: missing or invalid {e}") from None


# ----------------------------------------------------------------------------- session


def new_session_id(now: float | None = None) -> str:
    """A sortable, filesystem-safe id like ``20261213-114102-123``."""
    now = time.time() if now is None else now
    ms = int((now % 1) * 1000)
    return time.strftime("%Y%m%d-%H%M%S", time.localtime(now)) + f"-{ms:03d}"


class Session:
    """A session folder. Create with :meth:`create`, open an existing one with :meth:`open`."""

    CONFIG = "config.json"
    JOURNAL = "journal.jsonl"
    FRAMES = "frames.jsonl"
    COVERAGE = "coverage.jsonl"

    def __init__(self, path: Path) -> None:
        self.path = Path(path).resolve()
        self._journal: JsonlWriter | None = None
        self._frames: JsonlWriter | None = None
        self._coverage: JsonlWriter | None = None
        self._frame_lock = threading.Lock()
        self._frame_counts: dict[int, int] = {}

    # -- construction
    @classmethod
    def create(cls, root: Path, session_id: str | None = None) -> Session:
        """Make a new, empty session folder under ``root`` (``root/<id>``)."""
        root = Path(root)
        sid = session_id or new_session_id()
        path = root / sid
        if path.exists() and any(path.iterdir()):
            raise SessionError(f"session folder {path} already exists and is not empty")
        for sub in ("images", "sfm", "nerf"):
            (path / sub).mkdir(parents=True, exist_ok=True)
        s = cls(path)
        s.journal_event("session_created", session_id=sid)
        return s

    @classmethod
    def open(cls, path: Path) -> Session:
        """Open an existing session (complete or cut short)."""
        path = Path(path)
        if not path.is_dir():
            raise SessionError(f"no session folder at {path}", hint="pass sessions/<id>/")
        if not (path / cls.JOURNAL).exists() and not (path / cls.FRAMES).exists():
            raise SessionError(f"{path} is not an n3dr session (no journal.jsonl or frames.jsonl)")
        s = cls(path)
        s._frame_counts = {}
        for rec in s.read_frames()[0]:
            s._frame_counts[rec.uav] = max(s._frame_counts.get(rec.uav, 0), rec.index + 1)
        return s

    # -- paths
    @property
    def images_dir(self) -> Path:
        return self.path / "images"

    @property
    def sfm_dir(self) -> Path:
        return self.path / "sfm"

    @property
    def nerf_dir(self) -> Path:
        return self.path / "nerf"

    @property
    def truth_dir(self) -> Path:
        return self.path / "truth"

    def resolve(self, relative: str | os.PathLike[str]) -> Path:
        """Absolute path of a path read from a record; refuses anything outside the session."""
        rel = str(relative)
        if not rel or "\x00" in rel:
            raise SessionError(f"invalid path {rel!r} in session record")
        p = Path(rel)
        if p.is_absolute():
            raise SessionError(f"record path {rel!r} is absolute; session paths must be relative")
        full = (self.path / p).resolve()
        if full != self.path and self.path not in full.parents:
            raise SessionError(f"record path {rel!r} escapes the session folder {self.path}")
        return full

    # -- writers
    def write_config(self, config: Any) -> None:
        data = config.model_dump(mode="json") if hasattr(config, "model_dump") else config
        atomic_write_json(self.path / self.CONFIG, data)

    def read_config(self) -> dict[str, Any]:
        p = self.path / self.CONFIG
        if not p.exists():
            raise SessionError(f"{p} is missing")
        try:
            return json.loads(p.read_text())
        except ValueError as e:
            raise SessionError(f"{p} is not valid JSON: {e}") from None

    def _writer(self, attr: str, name: str) -> JsonlWriter:
        w = getattr(self, attr)
        if w is None:
            w = JsonlWriter(self.path / name)
            setattr(self, attr, w)
        return w

    def journal_event(self, event: str, **fields: Any) -> dict[str, Any]:
        """Append one event to ``journal.jsonl`` (fsynced before returning)."""
        record = {"t": time.time(), "event": event, **fields}
        self._writer("_journal", self.JOURNAL).append(record)
        return record

    def append_coverage(self, record: dict[str, Any]) -> None:
        self._writer("_coverage", self.COVERAGE).append({"t": time.time(), **record})

    def next_frame_index(self, uav: int) -> int:
        with self._frame_lock:
            n = self._frame_counts.get(uav, 0)
            self._frame_counts[uav] = n + 1
            return n

    def add_frame(
        self,
        *,
        uav: int,
        image: np.ndarray | None = None,
        encoded: bytes | None = None,
        suffix: str = ".png",
        t_capture: float,
        camera: CameraIntrinsics,
        pose: FramePose | None,
        section: int | None = None,
        **extra: Any,
    ) -> FrameRecord:
        """Journal one captured image: the image file first (atomically), then its record.

        Give either ``image`` (uint8 array, BGR or gray) or ``encoded`` bytes already in
        the format of ``suffix``. Non-finite poses are stored as ``None`` with a
        ``pose_invalid`` note rather than poisoning the file.
        """
        if (image is None) == (encoded is None):
            raise ValueError("add_frame: pass exactly one of image= or encoded=")
        index = self.next_frame_index(uav)
        rel = f"images/uav{uav}/{index:05d}{suffix}"
        path = self.path / rel
        if image is not None:
            atomic_write_image(path, image)
        else:
            atomic_write_bytes(path, encoded)  # type: ignore[arg-type]
        if pose is not None and not pose.is_finite():
            extra = {**extra, "pose_invalid": "non-finite pose"}
            pose = None
        rec = FrameRecord(uav, index, rel, float(t_capture), camera, pose, section, extra)
        self._writer("_frames", self.FRAMES).append(rec.to_dict())
        return rec

    # -- readers
    def read_journal(self) -> JsonlRead:
        return read_jsonl(self.path / self.JOURNAL)

    def read_frames(self) -> tuple[list[FrameRecord], list[str]]:
        """All frame records, plus a list of problems (torn tail, malformed or escaping records).

        Records whose image is missing are reported, not returned.
        """
        raw = read_jsonl(self.path / self.FRAMES)
        problems: list[str] = []
        if raw.torn_line is not None:
            problems.append(f"frames.jsonl: torn last line ignored ({len(raw.torn_line)} bytes)")
        for n in raw.bad_lines:
            problems.append(f"frames.jsonl: line {n} is corrupt, skipped")
        out: list[FrameRecord] = []
        for d in raw.records:
            try:
                rec = FrameRecord.from_dict(d)
                img = self.resolve(rec.file)
            except SessionError as e:
                problems.append(f"frames.jsonl: {e.message}")
                continue
            if not img.exists():
                problems.append(f"frames.jsonl: image {rec.file} is missing, skipped")
                continue
            out.append(rec)
        return out, problems

    def iter_frames(self) -> Iterator[FrameRecord]:
        yield from self.read_frames()[0]

    def close(self) -> None:
        for attr in ("_journal", "_frames", "_coverage"):
            w = getattr(self, attr)
            if w is not None:
                w.close()
                setattr(self, attr, None)

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Session({str(self.path)!r})"
