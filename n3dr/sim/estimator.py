"""Simulated state estimator: truth plus the error of the positioning system.

* ``loco`` (UWB TDoA): a slowly drifting bias (Ornstein-Uhlenbeck, ``bias_std_m`` per axis,
  time constant ``bias_tau_s``) plus fast correlated noise (``noise_std_m``, 0.3 s), total
  ≈ 6.4 cm per axis by default, and rare outliers (Poisson, ``outlier_rate_hz``) that push
  the estimate ``outlier_m`` away for ``outlier_duration_s``. During a UWB dropout the error
  random-walks (dead reckoning on the IMU).
* ``optitrack``: sub-millimetre (``mocap_std_m``) while external poses arrive; once they stop
  for more than ``mocap_timeout_s`` the error integrates a drifting velocity error.
* ``sim``: the truth (for debugging).

Yaw: loco ~1° with slow drift, optitrack ~0.1°. The filter's position variance
(``kalman.varPX/PY/PZ``) starts at 1 m² after a reset and converges within ~1 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class EstimatorParams:
    positioning: str = "loco"
    bias_std_m: float = 0.05
    bias_tau_s: float = 20.0
    noise_std_m: float = 0.04
    noise_tau_s: float = 0.3
    outlier_rate_hz: float = 0.02
    outlier_m: float = 0.6
    outlier_duration_s: float = 0.2
    mocap_std_m: float = 0.0003
    mocap_timeout_s: float = 0.2
    drift_vel_std_mps: float = 0.05
    yaw_std_rad: float = math.radians(1.0)


def _ou_step(x: np.ndarray, std: float, tau_s: float, dt_s: float, rng: np.random.Generator) -> np.ndarray:
    """One exact Ornstein-Uhlenbeck step with stationary std ``std`` and time constant ``tau_s``."""
    a = math.exp(-dt_s / max(tau_s, 1e-6))
    return a * x + std * math.sqrt(max(0.0, 1 - a * a)) * rng.standard_normal(x.shape)


def ou_window_mean_std(std: float, tau_s: float, window_s: float) -> float:
    """Standard deviation of the mean of a stationary OU process (std ``std``, time constant
    ``tau_s``) over a window of ``window_s`` seconds: σ · sqrt(2 (τ/T)² (T/τ − 1 + e^(−T/τ))).

    σ for a window much shorter than τ, σ · sqrt(2τ/T) for a long one. This is how much of the
    Loco bias survives in anything averaged over a flight (a world frame fitted to it).
    """
    r = max(float(window_s), 1e-9) / max(float(tau_s), 1e-9)
    if r < 1e-4:
        return float(std)
    return float(std * math.sqrt(2.0 / r**2 * (r - 1.0 + math.exp(-r))))


class Estimator:
    """Per-UAV estimate generator. ``update(dt, ...)`` is called at the physics rate."""

    def __init__(self, params: EstimatorParams, rng: np.random.Generator) -> None:
        if params.positioning not in ("loco", "optitrack", "sim"):
            raise ValueError(f"positioning must be loco, optitrack or sim, not {params.positioning!r}")
        self.p = params
        self.rng = rng
        p = params
        self.bias = rng.normal(0, p.bias_std_m, 3) if p.positioning == "loco" else np.zeros(3)
        self.noise = np.zeros(3)
        self.drift = np.zeros(3)
        self.drift_vel = np.zeros(3)
        self.yaw_err = 0.0
        self.outlier = np.zeros(3)
        self.outlier_left_s = 0.0
        self.var_p = 1.0
        self.t_since_reset_s = 0.0
        self.extra_outlier_rate_hz = 0.0
        self.last_error = np.zeros(3)

    def reset(self) -> None:
        """``kalman.resetEstimation``: the variance jumps up and re-converges."""
        self.var_p = 1.0
        self.t_since_reset_s = 0.0
        self.drift[:] = 0.0
        self.drift_vel[:] = 0.0

    def nominal_var_m2(self) -> float:
        p = self.p
        if p.positioning == "loco":
            return p.bias_std_m**2 + p.noise_std_m**2
        if p.positioning == "optitrack":
            return p.mocap_std_m**2
        return 1e-8

    def update(self, dt_s: float, true_pos_m: np.ndarray, true_yaw_rad: float, *, measurements_ok: bool = True,
               ext_pos_m: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """Advance by ``dt_s`` and return ``(estimated position (3,), estimated yaw)``.

        ``measurements_ok`` False means UWB dropout (loco) or no mocap (optitrack).
        ``ext_pos_m``: a recent external position (port 6) that overrides the noise model.
        """
        p, rng = self.p, self.rng
        self.t_since_reset_s += dt_s
        nominal = self.nominal_var_m2()
        if not measurements_ok:
            # dead reckoning: the error random-walks and the filter's variance grows
            self.drift_vel = _ou_step(self.drift_vel, p.drift_vel_std_mps, 5.0, dt_s, rng)
            self.drift = self.drift + self.drift_vel * dt_s
            self.var_p += 0.02 * dt_s
        else:
            # variance converges exponentially (tau 0.25 s) to its nominal level (after a reset too)
            self.var_p = nominal + (self.var_p - nominal) * math.exp(-dt_s / 0.25)
            self.drift *= math.exp(-dt_s / 0.3)
            self.drift_vel[:] = 0.0
        if p.positioning == "loco":
            self.bias = _ou_step(self.bias, p.bias_std_m, p.bias_tau_s, dt_s, rng)
            self.noise = _ou_step(self.noise, p.noise_std_m, p.noise_tau_s, dt_s, rng)
            rate = p.outlier_rate_hz + self.extra_outlier_rate_hz
            if measurements_ok and self.outlier_left_s <= 0 and rng.random() < rate * dt_s:
                d = rng.standard_normal(3)
                self.outlier = d / (np.linalg.norm(d) + 1e-9) * p.outlier_m
                self.outlier_left_s = p.outlier_duration_s
            if self.outlier_left_s > 0:
                self.outlier_left_s -= dt_s
            else:
                self.outlier[:] = 0.0
            err = self.bias + self.noise + self.outlier + self.drift
            self.yaw_err = float(_ou_step(np.array([self.yaw_err]), p.yaw_std_rad, 10.0, dt_s, rng)[0])
        elif p.positioning == "optitrack":
            self.noise = _ou_step(self.noise, p.mocap_std_m, 0.05, dt_s, rng)
            err = self.noise + self.drift
            self.yaw_err = float(_ou_step(np.array([self.yaw_err]), 0.1 * p.yaw_std_rad, 1.0, dt_s, rng)[0])
        else:
            err = np.zeros(3)
            self.yaw_err = 0.0
        if ext_pos_m is not None and measurements_ok:
            est = np.asarray(ext_pos_m, float) + self.noise * 0.1
        else:
            est = np.asarray(true_pos_m, float) + err
        self.last_error = est - np.asarray(true_pos_m, float)
        return est, float(true_yaw_rad + self.yaw_err)
