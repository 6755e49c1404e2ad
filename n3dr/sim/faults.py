"""Scripted faults of the virtual lab (``sim.faults`` in the config, ``--faults`` on the CLI).

:class:`FaultSchedule` answers, at simulation time ``t_s``, whether each fault is active.
Windows are ``[at_s, at_s + duration_s)``; a ``None`` duration means "for good". Random
faults (packet loss, corrupt/truncated frames) draw from the generator given to them.
"""

from __future__ import annotations

import numpy as np

from n3dr.sim.config import FaultsConfig


def _in_window(t_s: float, at_s: float | None, duration_s: float | None) -> bool:
    if at_s is None or t_s < at_s:
        return False
    return duration_s is None or t_s < at_s + duration_s


class FaultSchedule:
    """Which faults are active when, for the UAVs they apply to."""

    def __init__(self, cfg: FaultsConfig) -> None:
        self.cfg = cfg

    def applies_to(self, uav: int) -> bool:
        return self.cfg.uavs is None or uav in self.cfg.uavs

    def link_down(self, uav: int, t_s: float) -> bool:
        return self.applies_to(uav) and _in_window(t_s, self.cfg.link_drop_at_s, self.cfg.link_drop_duration_s)

    def drop_packet(self, uav: int, rng: np.random.Generator) -> bool:
        return self.applies_to(uav) and self.cfg.radio_loss_pct > 0 and rng.random() * 100.0 < self.cfg.radio_loss_pct

    def camera_stalled(self, uav: int, t_s: float) -> bool:
        return self.applies_to(uav) and _in_window(t_s, self.cfg.camera_stall_at_s, self.cfg.camera_stall_duration_s)

    def camera_disconnect_due(self, uav: int, t_s: float) -> bool:
        at = self.cfg.camera_disconnect_at_s
        return self.applies_to(uav) and at is not None and t_s >= at

    def lens_covered(self, uav: int, t_s: float) -> bool:
        return self.applies_to(uav) and _in_window(t_s, self.cfg.lens_covered_at_s, self.cfg.lens_covered_duration_s)

    def corrupt_frame(self, uav: int, rng: np.random.Generator) -> bool:
        return self.applies_to(uav) and self.cfg.cpx_corrupt_pct > 0 and rng.random() * 100.0 < self.cfg.cpx_corrupt_pct

    def truncate_frame(self, uav: int, rng: np.random.Generator) -> bool:
        return self.applies_to(uav) and self.cfg.cpx_truncate_pct > 0 and rng.random() * 100.0 < self.cfg.cpx_truncate_pct

    def motor_failed(self, uav: int, t_s: float) -> bool:
        return self.applies_to(uav) and _in_window(t_s, self.cfg.motor_fail_at_s, None)

    def battery_sag_v(self, uav: int) -> float:
        return self.cfg.battery_sag_v if self.applies_to(uav) else 0.0

    def uwb_outlier_rate_hz(self, uav: int) -> float:
        return self.cfg.uwb_outlier_rate_hz if self.applies_to(uav) else 0.0

    def uwb_down(self, uav: int, t_s: float) -> bool:
        return self.applies_to(uav) and _in_window(t_s, self.cfg.uwb_dropout_at_s, self.cfg.uwb_dropout_duration_s)

    def mocap_down(self, uav: int, t_s: float) -> bool:
        return self.applies_to(uav) and _in_window(t_s, self.cfg.mocap_dropout_at_s, self.cfg.mocap_dropout_duration_s)


def parse_fault_spec(spec: str) -> dict[str, object]:
    """``"radio_loss_pct=10,link_drop_at_s=5"`` → ``{"sim.faults.radio_loss_pct": "10", ...}``.

    Values stay strings; pydantic validates and converts them (an unknown name or a bad
    value becomes a one-line ConfigError). ``none`` means ``None``; ``uavs=0+1`` lists UAVs.
    """
    from n3dr.errors import ConfigError

    out: dict[str, object] = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        if "=" not in item:
            raise ConfigError(f"fault {item!r} is not NAME=VALUE", hint="e.g. --faults radio_loss_pct=10,link_drop_at_s=5")
        k, v = (x.strip() for x in item.split("=", 1))
        if k not in FaultsConfig.model_fields:
            raise ConfigError(f"unknown fault {k!r}", hint="known: " + ", ".join(FaultsConfig.model_fields))
        if v.lower() == "none":
            out[f"sim.faults.{k}"] = None
        elif k == "uavs":
            out[f"sim.faults.{k}"] = [int(x) for x in v.split("+") if x]
        else:
            out[f"sim.faults.{k}"] = v
    return out
