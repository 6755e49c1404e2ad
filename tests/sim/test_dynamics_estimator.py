"""Flight model, battery and estimator noise (pure, no sockets)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from n3dr.sim.dynamics import (
    Battery,
    BatteryParams,
    Obstacle,
    Vehicle,
    VehicleParams,
    _poly7_coeffs,
    _poly_eval,
)
from n3dr.sim.estimator import Estimator, EstimatorParams, _ou_step, ou_window_mean_std


def test_poly7_boundary_conditions():
    c = _poly7_coeffs(0.2, 0.5, -1.0, 1.7, 2.0)
    p0, v0, a0 = _poly_eval(c, 0.0)
    p1, v1, a1 = _poly_eval(c, 2.0)
    assert (p0, v0, a0) == pytest.approx((0.2, 0.5, -1.0), abs=1e-12)
    assert (p1, v1, a1) == pytest.approx((1.7, 0.0, 0.0), abs=1e-9)


def _fly(veh: Vehicle, t0: float, duration_s: float, dt: float = 0.01) -> float:
    t = t0
    for _ in range(int(round(duration_s / dt))):
        t += dt
        veh.step(t, dt)
    return t


def test_takeoff_goto_yaw_and_limits():
    veh = Vehicle(VehicleParams(hover_drift_std_m=0.0), np.random.default_rng(0), np.array([0.0, 0.0, 0.0]))
    veh.plan(0.0, np.array([0.0, 0.0, 0.5]), None, 2.0, "takeoff")
    t = _fly(veh, 0.0, 1.0)
    assert 0.15 < veh.pos_m[2] < 0.35  # half-way in time ≈ half-way in height (symmetric profile)
    t = _fly(veh, t, 1.5)
    assert veh.pos_m[2] == pytest.approx(0.5, abs=0.005)
    veh.plan(t, np.array([1.0, 0.0, 0.5]), 3.0, 1.0, "goto")  # yaw 3 rad: shortest way round
    vmax = 0.0
    for _ in range(150):
        t += 0.01
        veh.step(t, 0.01)
        vmax = max(vmax, float(np.linalg.norm(veh.vel_mps)))
    assert np.linalg.norm(veh.pos_m - [1.0, 0.0, 0.5]) < 0.01
    assert veh.yaw_rad == pytest.approx(3.0, abs=0.02)
    # a 7th-order rest-to-rest move peaks at 35/16 x the mean speed (1 m/s): 2.19 m/s > the 2 m/s limit
    assert vmax <= 2.0 + 1e-6
    veh.plan(t, np.array([1.0, 0.0, 0.0]), None, 2.0, "land")
    _fly(veh, t, 2.5)
    assert not veh.motors_on and veh.pos_m[2] == 0.0 and not veh.crashed


def test_crash_into_object_and_free_fall():
    ob = Obstacle(np.array([-0.27, -0.1, 0.9]), np.array([0.27, 0.1, 1.1]))
    veh = Vehicle(VehicleParams(hover_drift_std_m=0.0), np.random.default_rng(0), np.array([-1.0, 0.0, 0.0]), obstacles=[ob])
    veh.plan(0.0, np.array([-1.0, 0.0, 1.0]), None, 2.0, "takeoff")
    t = _fly(veh, 0.0, 2.5)
    veh.plan(t, np.array([0.0, 0.0, 1.0]), None, 2.0, "goto")  # straight through the object
    _fly(veh, t, 2.5)
    assert veh.crashed and veh.tumbled and "object" in veh.crash_reason
    assert not veh.motors_on and veh.pos_m[2] == 0.0  # fell to the floor
    veh2 = Vehicle(VehicleParams(hover_drift_std_m=0.0), np.random.default_rng(0), np.array([0.0, 0.0, 0.0]))
    veh2.plan(0.0, np.array([0.0, 0.0, 1.0]), None, 1.5, "takeoff")
    t = _fly(veh2, 0.0, 2.0)
    veh2.stop_motors()  # motors cut at 1 m: hits the floor at 4.4 m/s
    _fly(veh2, t, 1.0)
    assert veh2.crashed and "floor" in veh2.crash_reason


def _hover(z_m: float, rest_m: float = 0.03) -> tuple[Vehicle, float]:
    veh = Vehicle(VehicleParams(hover_drift_std_m=0.0, rest_height_m=rest_m), np.random.default_rng(0), np.array([0.0, 0.0, rest_m]))
    veh.plan(0.0, np.array([0.0, 0.0, z_m]), None, 1.0, "takeoff")
    return veh, _fly(veh, 0.0, 1.5)


def test_motor_failure_in_flight_falls_and_crashes():
    veh, t = _hover(0.5)
    assert veh.acc_body_z_g() == pytest.approx(1.0, abs=0.05)  # hovering: the accelerometer reads 1 g
    for _ in range(100):  # a whole second of normal flight never trips the tumble detector
        t += 0.01
        veh.step(t, 0.01)
    assert not veh.tumbled
    veh.fail_motor()
    t = _fly(veh, t, 0.1)
    assert veh.acc_body_z_g() == pytest.approx(0.0, abs=1e-6) and veh.tilt_for_s == 0.0  # free fall: no tumble yet
    assert veh.pos_m[2] < 0.5 and veh.roll_rad > 0.5  # falling and tipping over
    assert veh.plan(t, np.array([0.0, 0.0, 0.5]), None, 1.0, "goto")  # the commander still accepts setpoints ...
    _fly(veh, t, 0.6)
    # ... but there is no lift: 0.47 m of free fall reaches the floor at 3.0 m/s > 1 m/s
    assert veh.crashed and veh.tumbled and "floor" in veh.crash_reason
    assert not veh.motors_on and veh.pos_m[2] == pytest.approx(0.03)


def test_motor_failure_just_above_the_floor_is_caught_by_the_tumble_detector():
    veh, t = _hover(0.05)  # 2 cm above its legs: lands too softly for an impact crash
    veh.fail_motor()
    t = _fly(veh, t, 0.5)
    assert not veh.crashed and veh.motors_on  # lying on its side, motors running: tilted for less than 1 s
    assert veh.acc_body_z_g() == pytest.approx(0.0, abs=0.05)
    t = _fly(veh, t, 1.0)
    # tilted (accelerometer z < 0.5 g) for more than 1 s with the motors running: tumbled, crashed, motors cut
    assert veh.tumbled and veh.crashed and veh.crash_reason.startswith("tumbled") and not veh.motors_on


def test_battery_seven_minutes_and_pm_state():
    bat = Battery(BatteryParams())
    t, dt, t_low = 0.0, 0.1, None
    while t < 600:
        bat.step(dt, True, 3.2, 3.0)
        t += dt
        if t_low is None and bat.vbat(True) < 3.2:
            t_low = t
        if bat.state == 3:
            break
    # about 7 minutes of hover from full (issue): the loaded voltage reaches pm.lowVoltage at 6-8 min
    assert 360 <= t_low <= 480
    assert bat.state == 3 and t == pytest.approx(t_low + 5.0, abs=0.2)  # lowPower after 5 s below
    assert Battery(BatteryParams()).level_pct(False) == 100
    assert bat.level_pct(True) <= 10


@pytest.mark.parametrize("positioning,lo,hi", [("loco", 0.04, 0.11), ("optitrack", 0.0001, 0.0008)])
def test_estimator_noise_levels(positioning, lo, hi):
    errs = []
    for seed in range(4):  # 4 x 200 s: enough bias decorrelation (tau 20 s) for a stable std
        est = Estimator(EstimatorParams(positioning, outlier_rate_hz=0.0), np.random.default_rng(seed))
        truth = np.array([0.5, -0.5, 1.0])
        for k in range(20000):
            p, _ = est.update(0.01, truth, 0.0)
            if k % 10 == 0:
                errs.append(p - truth)
    std = np.std(np.array(errs), axis=0)
    # issue: loco 5-10 cm std (biased, drifting), optitrack sub-millimetre
    assert np.all((std > lo) & (std < hi)), std


def test_estimator_reset_variance_converges():
    est = Estimator(EstimatorParams("loco"), np.random.default_rng(0))
    for _ in range(200):
        est.update(0.01, np.zeros(3), 0.0)
    est.reset()
    assert est.var_p == 1.0
    vs = [est.update(0.01, np.zeros(3), 0.0) and est.var_p for _ in range(300)]
    assert vs[-1] - est.nominal_var_m2() < 1e-4
    # cflib's reset_estimator waits for max-min < 0.001 over 10 samples at 2 Hz: satisfied within ~2 s
    assert max(vs[100:]) - min(vs[100:]) < 0.02
    assert math.isfinite(vs[-1])


@pytest.mark.parametrize("window_s", [5.0, 25.0, 120.0])
def test_ou_window_mean_std_matches_the_simulated_bias(window_s):
    """The Loco bias's mean over a flight (what a fitted world frame inherits), against 4,000
    simulated OU paths stepped as the lab steps them (0.1 s). 4,000 samples give the sample
    std to ±2.2 % (1σ); 7 % is > 3σ."""
    rng = np.random.default_rng(3)
    std, tau, dt = 0.05, 20.0, 0.1
    x = rng.normal(0, std, 4000)
    acc = np.zeros_like(x)
    n = int(round(window_s / dt))
    for _ in range(n):
        acc += x
        x = _ou_step(x, std, tau, dt, rng)
    measured = float(np.std(acc / n))
    expected = ou_window_mean_std(std, tau, window_s)
    assert measured == pytest.approx(expected, rel=0.07)
    assert ou_window_mean_std(std, tau, 1e-6) == pytest.approx(std)
    assert ou_window_mean_std(std, tau, 2000.0) == pytest.approx(std * math.sqrt(2 * tau / 2000.0), rel=0.02)
