"""Flight model of a simulated Crazyflie: high-level planner, tracking, battery, crashes.

* Planner (like the firmware's ``planner.c`` / ``pptraj.c``): every takeoff, land and go_to
  is one 7th-order polynomial per axis (x, y, z, yaw) from the *current* reference
  position/velocity/acceleration to the goal at rest (zero velocity, acceleration and jerk)
  in exactly ``duration_s``. Yaw goals take the shortest way round.
* Vehicle: a PD tracker of the reference with acceleration (``accel_max_mps2``) and speed
  (``speed_max_mps``) limits, hover wobble (Ornstein-Uhlenbeck, ``hover_drift_std_m``) and
  optional gusts. Roll/pitch follow the commanded acceleration (small angles).
* Motors off in the air → free fall. Touching the floor faster than ``crash_speed_mps``,
  or touching the object, pedestal or walls, is a crash (tumbled, motors cut).
* A failed motor (:meth:`Vehicle.fail_motor`, the lab's ``motor_fail_at_s`` fault): no more lift,
  the drone tips over (``tip_rate_rps``) and falls. The firmware supervisor's tumble detector
  runs on the accelerometer's body-z reading (specific force, in g): tilted (< 0.5 g) for 1 s or
  upside down (< -0.2 g) for 0.1 s is *tumbled*; free fall (< 0.1 g on every axis) restarts the
  timers. Tumbled while the motors run is a *crash*: motors cut (the supervisor's crashed state).
* Battery: open-circuit voltage from the state of charge, sag under load; about 7 minutes of
  hover from full with an AI-deck before the loaded voltage reaches 3.2 V (``pm.lowVoltage``).
  ``pm.state`` follows the firmware: lowPower (3) once below ``pm.lowVoltage`` for 5 s,
  shutdown (4) below ``pm.criticalLowVoltage`` for 5 s. There is no auto-land.

All times are simulation seconds; ``step(dt)`` is called at the physics rate (100 Hz).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

G_MPS2 = 9.81
# firmware bat671723HS25C table: loaded voltage at 0, 10, ..., 90 % charge
_BAT_LEVEL_V = np.array([3.00, 3.78, 3.83, 3.87, 3.89, 3.92, 3.96, 4.00, 4.04, 4.10])


def _poly7_coeffs(p0: float, v0: float, a0: float, p1: float, T: float) -> np.ndarray:
    """Coefficients c[0..7] of p(t) = sum c_k t^k with p(0)=p0, p'(0)=v0, p''(0)=a0, p'''(0)=0,
    p(T)=p1 and zero velocity, acceleration and jerk at T."""
    T = max(T, 1e-3)
    c = np.zeros(8)
    c[0], c[1], c[2], c[3] = p0, v0, a0 / 2.0, 0.0
    # remaining 4 unknowns c4..c7 from the end conditions
    A = np.array([[T**k for k in range(4, 8)],
                  [k * T ** (k - 1) for k in range(4, 8)],
                  [k * (k - 1) * T ** (k - 2) for k in range(4, 8)],
                  [k * (k - 1) * (k - 2) * T ** (k - 3) for k in range(4, 8)]], float)
    rhs = np.array([
        p1 - (c[0] + c[1] * T + c[2] * T**2),
        -(c[1] + 2 * c[2] * T),
        -(2 * c[2]),
        0.0,
    ])
    c[4:] = np.linalg.solve(A, rhs)
    return c


def _poly_eval(c: np.ndarray, t: float) -> tuple[float, float, float]:
    p = v = a = 0.0
    for k in range(8):
        p += c[k] * t**k
        if k >= 1:
            v += k * c[k] * t ** (k - 1)
        if k >= 2:
            a += k * (k - 1) * c[k] * t ** (k - 2)
    return p, v, a


@dataclass
class Segment:
    """One planned trajectory piece, (4, 8) coefficients for x, y, z, yaw."""

    coeffs: np.ndarray
    t_start_s: float
    duration_s: float
    kind: str  # takeoff | land | goto

    def eval(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tau = min(max(t_s - self.t_start_s, 0.0), self.duration_s)
        out = np.array([_poly_eval(c, tau) for c in self.coeffs])  # (4, 3)
        return out[:, 0], out[:, 1], out[:, 2]

    def finished(self, t_s: float) -> bool:
        return t_s - self.t_start_s >= self.duration_s


@dataclass
class BatteryParams:
    full_v: float = 4.2
    hover_duration_s: float = 420.0
    """Time from full to ``low_v`` (loaded) in hover, AI-deck included."""
    idle_drain_per_s: float = 1.0 / 20000.0
    load_sag_v: float = 0.25


class Battery:
    """State of charge and the voltage ``pm.vbat`` would read."""

    def __init__(self, p: BatteryParams, soc: float = 1.0) -> None:
        self.p = p
        self.soc = soc
        self.extra_sag_v = 0.0
        self.low_for_s = 0.0
        self.critical_for_s = 0.0
        self.state = 0

    def ocv(self) -> float:
        """Open-circuit voltage from the state of charge (piecewise linear, LiPo-like)."""
        s = np.array([0.0, 0.05, 0.15, 0.4, 0.8, 1.0])
        v = np.array([3.0, 3.35, 3.55, 3.72, 3.95, self.p.full_v])
        return float(np.interp(self.soc, s, v))

    def vbat(self, motors_on: bool) -> float:
        return self.ocv() - ((self.p.load_sag_v + self.extra_sag_v) if motors_on else 0.0)

    def step(self, dt_s: float, motors_on: bool, low_v: float, critical_v: float) -> None:
        # hover drain chosen so that the loaded voltage hits ~3.2 V after hover_duration_s
        drain = (0.9 / self.p.hover_duration_s) if motors_on else self.p.idle_drain_per_s
        self.soc = max(0.0, self.soc - drain * dt_s)
        v = self.vbat(motors_on)
        self.low_for_s = self.low_for_s + dt_s if v < low_v else 0.0
        self.critical_for_s = self.critical_for_s + dt_s if v < critical_v else 0.0
        if self.critical_for_s >= 5.0:
            self.state = 4
        elif self.low_for_s >= 5.0:
            self.state = 3
        elif self.state not in (3, 4):
            self.state = 0

    def level_pct(self, motors_on: bool) -> int:
        v = self.vbat(motors_on)
        i = int(np.searchsorted(_BAT_LEVEL_V, v, side="right"))
        return int(min(100, max(0, i * 10)))


@dataclass
class VehicleParams:
    speed_max_mps: float = 2.0
    accel_max_mps2: float = 6.0
    kp: float = 12.0
    kd: float = 7.0
    hover_drift_std_m: float = 0.005
    gust_std_mps: float = 0.0
    crash_speed_mps: float = 1.0
    radius_m: float = 0.06
    yaw_rate_max_rps: float = math.radians(400)
    rest_height_m: float = 0.0
    """Height of the body origin above the floor when the drone stands on it (its legs and battery)."""
    tip_rate_rps: float = 8.0
    """Roll rate of a drone that lost a motor (it tips over towards the dead motor's side)."""
    tumble_tilt_acc_z_g: float = 0.5
    tumble_tilt_s: float = 1.0
    tumble_upside_down_acc_z_g: float = -0.2
    tumble_upside_down_s: float = 0.1
    free_fall_g: float = 0.1
    """The firmware supervisor's tumble detector (supervisor.c): thresholds on the accelerometer, in g."""


@dataclass
class Obstacle:
    """Axis-aligned box the vehicle must not touch: (lo (3,), hi (3,))."""

    lo: np.ndarray
    hi: np.ndarray
    name: str = "object"


@dataclass
class Vehicle:
    """Truth state of one drone and its high-level commander."""

    p: VehicleParams
    rng: np.random.Generator
    pos_m: np.ndarray
    obstacles: list[Obstacle] = field(default_factory=list)
    room_half_m: float = 3.0
    vel_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acc_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_rad: float = 0.0
    yaw_rate_rps: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    motors_on: bool = False
    flying: bool = False
    crashed: bool = False
    tumbled: bool = False
    crash_reason: str = ""
    motor_failed: bool = False
    tilt_for_s: float = 0.0
    upside_down_for_s: float = 0.0
    segment: Segment | None = None
    ref: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    wobble_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gust_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))

    # ---- commands (planner)
    def _ref_state(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.segment is not None:
            return self.segment.eval(t_s)
        if self.ref is not None:
            return self.ref
        s = np.array([*self.pos_m, self.yaw_rad])
        return s, np.zeros(4), np.zeros(4)

    def plan(self, t_s: float, goal: np.ndarray, yaw_goal: float | None, duration_s: float, kind: str) -> bool:
        """Start a trajectory to ``goal`` (3,) (yaw ``yaw_goal`` or keep) lasting ``duration_s``."""
        if self.crashed or self.tumbled:
            return False
        p0, v0, a0 = self._ref_state(t_s)
        if kind == "takeoff" and not self.flying:
            p0, v0, a0 = np.array([*self.pos_m, self.yaw_rad]), np.zeros(4), np.zeros(4)
        yaw0 = p0[3]
        yg = yaw0 if yaw_goal is None else yaw0 + math.remainder(yaw_goal - yaw0, 2 * math.pi)
        g = np.array([goal[0], goal[1], goal[2], yg])
        coeffs = np.stack([_poly7_coeffs(p0[i], v0[i], a0[i], g[i], duration_s) for i in range(4)])
        self.segment = Segment(coeffs, t_s, max(duration_s, 1e-3), kind)
        if kind == "takeoff":
            self.motors_on = True
            self.flying = True
        return True

    def fail_motor(self) -> None:
        """A motor (or propeller) fails: from now on no lift; the drone tips over and falls."""
        self.motor_failed = True

    def stop_motors(self) -> None:
        self.motors_on = False
        self.segment = None
        self.ref = None

    # ---- physics
    def _collides(self) -> str:
        r = self.p.radius_m
        for ob in self.obstacles:
            if np.all(self.pos_m > ob.lo - r) and np.all(self.pos_m < ob.hi + r):
                return ob.name
        if np.any(np.abs(self.pos_m[:2]) > self.room_half_m - r):
            return "wall"
        return ""

    def _crash(self, reason: str) -> None:
        if not self.crashed:
            self.crash_reason = reason
        self.crashed = True
        self.tumbled = True
        self.stop_motors()
        self.flying = False

    def acc_body_z_g(self) -> float:
        """What the accelerometer's z axis reads (specific force along the body z axis), in g."""
        f = self.acc_mps2 + np.array([0.0, 0.0, G_MPS2])
        cr, sr, cp, sp = math.cos(self.roll_rad), math.sin(self.roll_rad), math.cos(self.pitch_rad), math.sin(self.pitch_rad)
        cy, sy = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        zb = (cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr)  # third column of Rz(yaw) Ry(pitch) Rx(roll)
        return float(f[0] * zb[0] + f[1] * zb[1] + f[2] * zb[2]) / G_MPS2

    def _supervise_tumble(self, dt_s: float) -> None:
        """The firmware supervisor's tumble detector; tumbled with the motors running → crashed, motors cut."""
        p = self.p
        if float(np.linalg.norm(self.acc_mps2 + np.array([0.0, 0.0, G_MPS2]))) < p.free_fall_g * G_MPS2:
            self.tilt_for_s = self.upside_down_for_s = 0.0  # falling is fine (the timers restart)
            return
        acc_z = self.acc_body_z_g()
        self.tilt_for_s = self.tilt_for_s + dt_s if acc_z < p.tumble_tilt_acc_z_g else 0.0
        self.upside_down_for_s = self.upside_down_for_s + dt_s if acc_z < p.tumble_upside_down_acc_z_g else 0.0
        if self.tilt_for_s > p.tumble_tilt_s or self.upside_down_for_s > p.tumble_upside_down_s:
            self.tumbled = True
            if self.motors_on:
                self._crash(f"tumbled (accelerometer z {acc_z:+.2f} g)")

    def step(self, t_s: float, dt_s: float) -> None:
        """Advance the truth state by ``dt_s`` (simulation seconds)."""
        p = self.p
        if self.motors_on and self.motor_failed:
            # no lift: it falls while tipping over; on the floor it lies on its side, the motors still running
            grounded = self.pos_m[2] <= p.rest_height_m
            acc = np.zeros(3) if grounded else np.array([0.0, 0.0, -G_MPS2])
            self.roll_rad = min(math.pi / 2, self.roll_rad + p.tip_rate_rps * dt_s)
            self.yaw_rate_rps = 0.0
        elif self.motors_on:
            ref_p, ref_v, ref_a = self._ref_state(t_s)
            if self.segment is not None and self.segment.finished(t_s):
                seg = self.segment
                self.segment = None
                self.ref = (ref_p, np.zeros(4), np.zeros(4))
                if seg.kind == "land" and self.pos_m[2] < 0.2:
                    # the firmware's planner ends the landing; the drone settles on the floor
                    self.stop_motors()
                    self.flying = False
                    self.pos_m[2] = self.p.rest_height_m
                    self.vel_mps = np.zeros(3)
            self.wobble_m = self.wobble_m * math.exp(-dt_s / 1.0) + p.hover_drift_std_m * math.sqrt(
                1 - math.exp(-2 * dt_s / 1.0)) * self.rng.standard_normal(3)
            if p.gust_std_mps > 0:
                self.gust_mps = self.gust_mps * math.exp(-dt_s / 2.0) + p.gust_std_mps * math.sqrt(
                    1 - math.exp(-2 * dt_s / 2.0)) * self.rng.standard_normal(3)
            target = ref_p[:3] + self.wobble_m
            acc = p.kp * (target - self.pos_m) + p.kd * (ref_v[:3] + self.gust_mps - self.vel_mps) + ref_a[:3]
            n = np.linalg.norm(acc)
            if n > p.accel_max_mps2:
                acc *= p.accel_max_mps2 / n
            if not self.motors_on:  # landing finished this step
                acc = np.zeros(3)
            yaw_err = math.remainder(ref_p[3] - self.yaw_rad, 2 * math.pi)
            self.yaw_rate_rps = float(np.clip(10.0 * yaw_err + ref_v[3], -p.yaw_rate_max_rps, p.yaw_rate_max_rps))
        else:
            acc = np.array([0.0, 0.0, -G_MPS2]) if self.pos_m[2] > p.rest_height_m else np.zeros(3)
            self.yaw_rate_rps = 0.0
        self.acc_mps2 = acc
        self.vel_mps = self.vel_mps + acc * dt_s
        sp = np.linalg.norm(self.vel_mps)
        if self.motors_on and sp > p.speed_max_mps:
            self.vel_mps *= p.speed_max_mps / sp
        self.pos_m = self.pos_m + self.vel_mps * dt_s
        self.yaw_rad = math.remainder(self.yaw_rad + self.yaw_rate_rps * dt_s, 2 * math.pi)
        # attitude from the horizontal acceleration (body x forward, y left)
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        ax_b = c * acc[0] + s * acc[1]
        ay_b = -s * acc[0] + c * acc[1]
        flown = self.motors_on and not self.motor_failed
        self.pitch_rad = math.atan2(ax_b, G_MPS2) if flown else self.pitch_rad
        self.roll_rad = -math.atan2(ay_b, G_MPS2) if flown else self.roll_rad
        # contacts
        hit = "" if self.crashed else self._collides()  # a crashed drone tumbles down to the floor
        if hit and (self.motors_on or np.linalg.norm(self.vel_mps) > 0.05):
            self._crash(f"hit the {hit}")
            self.vel_mps = np.zeros(3)
        if self.pos_m[2] <= p.rest_height_m:
            vz = self.vel_mps[2]
            self.pos_m[2] = p.rest_height_m
            if vz < -p.crash_speed_mps:
                self._crash(f"hit the floor at {-vz:.1f} m/s")
            elif self.motors_on and self.segment is not None and self.segment.kind == "land":
                pass
            elif not self.motors_on:
                self.flying = False
            self.vel_mps = np.zeros(3)
            if not self.motors_on:
                self.roll_rad = self.pitch_rad = 0.0 if not self.tumbled else math.pi / 2
            if self.motors_on:
                self.acc_mps2 = np.zeros(3)  # standing (or lying) on the floor
        self._supervise_tumble(dt_s)

    def quat_xyzw(self) -> np.ndarray:
        from n3dr.geometry import R_to_quat_xyzw, rpy_to_R

        return R_to_quat_xyzw(rpy_to_R(self.roll_rad, self.pitch_rad, self.yaw_rad))
