"""Configuration: pydantic models, TOML presets in ``configs/`` and command-line overrides.

Resolution order (later wins): the models' defaults → ``configs/default.toml`` → the
preset or file named by ``--config`` → command flags (``--uavs``, ``--regions`` …) →
``--set section.key=value`` (repeatable; values parse as TOML, bare words as strings).
Any invalid value raises :class:`~n3dr.errors.ConfigError` with one line naming the field,
the value and what is allowed, before anything is started or flown.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator

from n3dr.configbase import Section
from n3dr.errors import ConfigError
from n3dr.evaluate.config import EvaluationConfig
from n3dr.fusion.config import FusionConfig
from n3dr.mission.config import FlightConfig
from n3dr.nearrt.config import PreprocessConfig, SfmConfig
from n3dr.nerf.config import NerfConfig
from n3dr.planning.config import PlanningConfig
from n3dr.sim.config import SimConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "CameraConfig",
    "EvaluationConfig",
    "MissionConfig",
    "N3drConfig",
    "NerfConfig",
    "PlanningConfig",
    "PreprocessConfig",
    "SfmConfig",
    "SimConfig",
    "UavConfig",
    "configs_dir",
    "load_config",
]

Vec3 = tuple[float, float, float]


class UavConfig(Section):
    """One drone: how to reach it and where it starts."""

    name: str = Field("cf", min_length=1, description="Label shown in the dashboard and the journal.")
    uri: str = Field(..., min_length=6, description="cflib URI: radio://0/80/2M/E7E7E7E7E7 in the lab, udp://127.0.0.1:19850 in the virtual lab.")
    aideck_host: str = Field(..., min_length=1, description="AI-deck WiFi host (192.168.4.1 in AP mode; 127.0.0.1 in the virtual lab).")
    aideck_port: int = Field(5000, ge=1, le=65535, description="AI-deck CPX TCP port.")
    start_position_m: Vec3 = Field((0.0, 0.0, 0.0), description="Take-off position on the floor, world frame.")
    mocap_name: str | None = Field(None, description="Rigid-body name in OptiTrack (optitrack positioning only).")

    @field_validator("uri")
    @classmethod
    def _uri_scheme(cls, v: str) -> str:
        if not v.startswith(("radio://", "udp://", "usb://", "tcp://")):
            raise ValueError("must start with radio://, udp://, usb:// or tcp://")
        return v


class CameraConfig(Section):
    """The AI-deck camera as the images arrive."""

    mode: Literal["bw", "rgb"] = Field("bw", description="Greyscale (HM01B0) or colour (raw Bayer) camera.")
    width_px: int = Field(324, ge=16, le=4096, description="Image width in pixels.")
    height_px: int = Field(244, ge=16, le=4096, description="Image height in pixels.")
    fx_px: float = Field(183.0, gt=0.0, description="Focal length x in pixels (calibrated).")
    fy_px: float = Field(183.0, gt=0.0, description="Focal length y in pixels (calibrated).")
    cx_px: float = Field(162.0, ge=0.0, description="Principal point x in pixels.")
    cy_px: float = Field(122.0, ge=0.0, description="Principal point y in pixels.")
    dist: tuple[float, float, float, float] = Field((0.0, 0.0, 0.0, 0.0), description="OpenCV distortion k1, k2, p1, p2.")
    mount_pitch_down_rad: float = Field(0.0, ge=-1.6, le=1.6, description="Camera tilt below the body's forward axis.")
    capture_latency_s: float = Field(
        0.0, ge=0.0, le=2.0, description="Delay from exposure to the image header's arrival at the host (measure it once per deck and firmware); an image's pose is looked up at header arrival minus this."
    )

    @model_validator(mode="after")
    def _principal_point_inside(self) -> CameraConfig:
        if not (self.cx_px < self.width_px and self.cy_px < self.height_px):
            raise ValueError(f"principal point ({self.cx_px}, {self.cy_px}) lies outside the {self.width_px}x{self.height_px} image")
        return self

    def intrinsics(self):  # -> CameraIntrinsics (import kept local: geometry pulls numpy/scipy)
        from n3dr.geometry import CameraIntrinsics

        return CameraIntrinsics(self.width_px, self.height_px, self.fx_px, self.fy_px, self.cx_px, self.cy_px, self.dist)


def _default_uavs() -> list[UavConfig]:
    return [
        UavConfig(name="cf0", uri="radio://0/80/2M/E7E7E7E7E7", aideck_host="192.168.4.1", start_position_m=(-1.0, 0.0, 0.0)),
        UavConfig(name="cf1", uri="radio://0/80/2M/E7E7E7E7E8", aideck_host="192.168.4.2", start_position_m=(1.0, 0.0, 0.0)),
    ]


class MissionConfig(Section):
    """What ``n3dr fly`` does: which drones, where they orbit, when to stop."""

    uavs: list[UavConfig] = Field(default_factory=_default_uavs, min_length=1, max_length=2, description="The drones; the first `n_uavs` of them fly.")
    n_uavs: int = Field(2, ge=1, le=2, description="How many of the configured drones fly (1 or 2).")
    positioning: Literal["loco", "optitrack", "sim"] = Field("loco", description="Position source: Loco UWB, OptiTrack via motioncapture, or the virtual lab's truth.")
    mocap_host: str | None = Field(None, description="OptiTrack (Motive) server address, optitrack positioning only.")
    orbit_center_m: Vec3 = Field((0.0, 0.0, 0.0), description="Centre of the orbit on the floor (x, y) and object base height (z).")
    orbit_radius_m: float | Literal["auto"] = Field(
        "auto",
        description="Orbit radius around the object, metres, or auto: the radius at which the object's bounding sphere fills object_fill_fraction of the image's shorter side, never closer than min_clearance_m (n3dr.planning.orbit).",
    )
    altitude_m: float | Literal["auto"] = Field(
        "auto",
        description="Flight altitude of the first UAV's (first) ring, metres, or auto: from the object's height and the camera (n3dr.planning.orbit).",
    )
    rings: int | Literal["auto"] = Field(
        "auto",
        description="Orbit rings at different altitudes (1-3; the paper flies 2-3 circles), or auto: more than one only for objects taller than ring_max_aspect x their width.",
    )
    object_size_m: Vec3 | None = Field(
        None,
        description="Size (x, y, z) of the object's axis-aligned bounding box, metres, as measured by the operator; None: estimated from the first near-RT cloud.",
    )
    object_fill_fraction: float = Field(
        0.8, gt=0.05, lt=1.0, description="Auto radius: fraction of the image's shorter side the object's bounding sphere (of one ring's slab) fills."
    )
    min_clearance_m: float = Field(
        0.3, ge=0.05, le=3.0, description="Auto radius: smallest horizontal distance between the orbit and the object's bounding box (propellers, downwash)."
    )
    ring_max_aspect: float = Field(
        1.5, gt=0.2, le=10.0, description="Auto rings: a ring covers a slab of the object at most this many times as tall as the object is wide."
    )
    max_view_elevation_deg: float = Field(
        35.0, ge=0.0, le=80.0,
        description="Auto altitude: the top ring is raised until the object's top is seen from this elevation, as far as the object's box still fits the image.",
    )
    top_ring: Literal["auto", "on", "off"] = Field(
        "auto",
        description="Auto altitude: on adds a ring above the object (when fewer than 3 rings) from which its top face is seen at least top_view_elevation_deg and fits the image, if the rings cannot see it; auto: the same for objects no taller than ring_max_aspect x their width only (their top face is a large part of them); off: the rings only.",
    )
    top_ring_max_spacing_deg: float = Field(
        12.0, gt=0.0, le=90.0,
        description="top_ring = auto: added only when the image budget leaves the static orbit's other rings images at most this far apart (with fewer images every one goes to the sides: SfM needs the overlap).",
    )
    top_view_elevation_deg: float = Field(
        8.0, ge=0.0, le=60.0,
        description="top_ring = auto: the top face counts as seen when the highest ring looks down on its centre from at least this elevation.",
    )
    fallback_orbit_radius_m: float = Field(
        1.0, gt=0.1, le=5.0, description="Auto radius before anything is known about the object (no object_size_m, no cloud yet), metres."
    )
    fallback_altitude_m: float = Field(
        1.0, gt=0.1, le=3.0, description="Auto altitude before anything is known about the object, metres."
    )
    delta_z_m: float = Field(0.10, ge=0.0, le=1.0, description="Altitude offset between the two UAVs (paper: 10 cm).")
    regions: int = Field(4, ge=1, le=36, description="Number R of angular regions the orbit is divided into (paper: 2, 4, 6, 8).")
    tau_coverage: int | Literal["auto"] = Field(
        "auto",
        description="Coverage threshold τ: minimum visible-cluster size of every region to terminate, or auto: from each region's visible object surface and the observed point density (n3dr.planning.coverage).",
    )
    r_filter_m: float = Field(0.6, gt=0.0, description="Points farther than this from the object centroid are discarded (R_filter).")
    object_centroid_m: Vec3 | Literal["auto"] = Field("auto", description="Object centroid C_obj, or auto to estimate it robustly from the cloud.")
    image_budget: int = Field(250, ge=2, description="Stop after this many images in total.")
    time_limit_s: float = Field(420.0, gt=0.0, description="Mission wall-clock limit; all UAVs land when it is reached.")
    battery_land_v: float = Field(3.4, ge=3.0, le=4.2, description="A UAV lands when its battery voltage under load drops below this.")
    takeoff_duration_s: float = Field(2.5, gt=0.0, le=30.0, description="Take-off duration of the high-level commander.")
    command_timeout_s: float = Field(5.0, gt=0.0, le=60.0, description="Timeout on every command sent to a drone.")
    camera: CameraConfig = Field(default_factory=CameraConfig, description="The AI-deck camera.")
    flight: FlightConfig = Field(default_factory=FlightConfig, description="How the daemon flies, captures and watches the drones (n3dr.mission).")

    @field_validator("orbit_radius_m")
    @classmethod
    def _radius_range(cls, v: float | str) -> float | str:
        if v != "auto" and not 0.1 < float(v) <= 5.0:
            raise ValueError("must be auto or a radius in (0.1, 5.0] metres")
        return v

    @field_validator("altitude_m")
    @classmethod
    def _altitude_range(cls, v: float | str) -> float | str:
        if v != "auto" and not 0.1 < float(v) <= 3.0:
            raise ValueError("must be auto or an altitude in (0.1, 3.0] metres")
        return v

    @field_validator("rings")
    @classmethod
    def _rings_range(cls, v: int | str) -> int | str:
        if v != "auto" and not 1 <= int(v) <= 3:
            raise ValueError("must be auto or 1, 2 or 3")
        return v

    @field_validator("tau_coverage")
    @classmethod
    def _tau_range(cls, v: int | str) -> int | str:
        if v != "auto" and int(v) < 1:
            raise ValueError("must be auto or an integer >= 1")
        return v

    @field_validator("object_size_m")
    @classmethod
    def _size_positive(cls, v: Vec3 | None) -> Vec3 | None:
        if v is not None and not all(0.005 <= float(x) <= 5.0 for x in v):
            raise ValueError("every side must be between 0.005 and 5 metres")
        return v

    @model_validator(mode="after")
    def _enough_uavs(self) -> MissionConfig:
        if self.n_uavs > len(self.uavs):
            raise ValueError(f"n_uavs = {self.n_uavs} but only {len(self.uavs)} UAV(s) are configured in mission.uavs")
        return self

    @property
    def active_uavs(self) -> list[UavConfig]:
        return self.uavs[: self.n_uavs]


class N3drConfig(Section):
    """The whole resolved configuration; written into every session as config.json."""

    mission: MissionConfig = Field(default_factory=MissionConfig, description="Mission (fly).")
    sim: SimConfig = Field(default_factory=SimConfig, description="Virtual lab.")
    sfm: SfmConfig = Field(default_factory=SfmConfig, description="Near-RT SfM and preprocessing.")
    planning: PlanningConfig = Field(default_factory=PlanningConfig, description="Coverage manager.")
    nerf: NerfConfig = Field(default_factory=NerfConfig, description="NeRF reconstruction.")
    evaluation: EvaluationConfig = Field(default_factory=EvaluationConfig, description="Evaluation.")
    fusion: FusionConfig = Field(default_factory=FusionConfig, description="Location-aware fusion (n3dr reconstruct SESSION).")
    sessions_dir: str = Field("sessions", min_length=1, description="Folder new sessions are created in.")


# ----------------------------------------------------------------------------- loading


def configs_dir() -> Path:
    """The folder of TOML presets: ``$N3DR_CONFIGS`` or the repository's ``configs/``."""
    env = os.environ.get("N3DR_CONFIGS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "configs"


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {path} is not valid TOML: {e}") from None


def resolve_preset(name_or_path: str) -> Path:
    """``sim`` → ``configs/sim.toml``; an existing path is used as is."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or os.sep in name_or_path:
        return p
    candidate = configs_dir() / f"{name_or_path}.toml"
    if not candidate.exists():
        known = sorted(q.stem for q in configs_dir().glob("*.toml"))
        raise ConfigError(f"unknown config preset {name_or_path!r}", hint=f"known presets: {', '.join(known) or 'none'}; or give a .toml path")
    return candidate


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; ``over`` wins; lists are replaced, not merged."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def parse_set(expr: str) -> tuple[list[str], Any]:
    """Parse ``section.key=value``; the value is read as TOML (``3``, ``true``, ``[1,2]``, ``"x"``) or a bare string."""
    if "=" not in expr:
        raise ConfigError(f"--set {expr!r}: expected section.key=value")
    key, raw = expr.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set {expr!r}: empty key")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return parts, value


def _set_path(d: dict[str, Any], parts: list[str], value: Any) -> None:
    cur = d
    for p in parts[:-1]:
        nxt = cur.get(p)
        if not isinstance(nxt, dict):
            nxt = {}
            cur[p] = nxt
        cur = nxt
    cur[parts[-1]] = value


def format_validation_error(e: ValidationError) -> str:
    """One line naming the field, the value and what is allowed."""
    err = e.errors()[0]
    loc = ".".join(str(p) for p in err.get("loc", ())) or "config"
    msg = err.get("msg", "invalid")
    if err.get("type") == "extra_forbidden":
        return f"invalid config: unknown key {loc!r}"
    value = err.get("input")
    shown = json.dumps(value, default=str) if not isinstance(value, dict) else "{…}"
    if len(shown) > 60:
        shown = shown[:57] + "..."
    more = f" (and {len(e.errors()) - 1} more problem(s))" if len(e.errors()) > 1 else ""
    return f"invalid config: {loc} = {shown}: {msg}{more}"


def load_config(
    preset: str | None = None,
    *,
    overrides: dict[str, Any] | None = None,
    sets: list[str] | None = None,
    include_default: bool = True,
) -> N3drConfig:
    """Resolve the configuration (see the module docstring for the order).

    Args:
        preset: a preset name in ``configs/`` (``sim``, ``lab-loco`` …) or a TOML path.
        overrides: dotted keys → values from command flags, e.g. ``{"mission.regions": 4}``.
        sets: raw ``--set`` expressions.
    """
    data: dict[str, Any] = {}
    default = configs_dir() / "default.toml"
    if include_default and default.exists():
        data = _read_toml(default)
    if preset:
        data = deep_merge(data, _read_toml(resolve_preset(preset)))
    for key, value in (overrides or {}).items():
        if value is not None:
            _set_path(data, key.split("."), value)
    for expr in sets or []:
        parts, value = parse_set(expr)
        _set_path(data, parts, value)
    try:
        return N3drConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e)) from None


def config_from_json(path: Path) -> N3drConfig:
    """Read a resolved config back (e.g. a session's config.json)."""
    try:
        return N3drConfig.model_validate_json(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path} does not exist") from None
    except ValidationError as e:
        raise ConfigError(format_validation_error(e)) from None


def dump_toml(config: N3drConfig) -> str:
    """The config as TOML (None values are omitted: TOML has no null)."""
    import tomli_w

    def strip_none(o: Any) -> Any:
        if isinstance(o, dict):
            return {k: strip_none(v) for k, v in o.items() if v is not None}
        if isinstance(o, list):
            return [strip_none(v) for v in o]
        return o

    return tomli_w.dumps(strip_none(config.model_dump(mode="json")))
