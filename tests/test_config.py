"""Configuration: presets, round-trips, overrides and every kind of invalid value."""

from __future__ import annotations

import json

import pytest

from n3dr.config import (
    N3drConfig,
    config_from_json,
    configs_dir,
    dump_toml,
    load_config,
    parse_set,
)
from n3dr.errors import ConfigError

PRESETS = ["default", "sim", "lab-loco", "lab-optitrack"]


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_loads(preset: str) -> None:
    c = load_config(preset)
    assert 1 <= c.mission.n_uavs <= len(c.mission.uavs)
    assert c.mission.delta_z_m == pytest.approx(0.10)  # the paper's 10 cm offset is the default


def test_sim_preset_points_at_loopback() -> None:
    c = load_config("sim")
    assert c.mission.positioning == "sim"
    assert [u.uri for u in c.mission.uavs] == ["udp://127.0.0.1:19850", "udp://127.0.0.1:19851"]
    assert [u.aideck_port for u in c.mission.uavs] == [5000, 5001]


@pytest.mark.parametrize("preset", PRESETS)
def test_json_round_trip(preset: str, tmp_path) -> None:
    c = load_config(preset)
    p = tmp_path / "config.json"
    p.write_text(c.model_dump_json())
    assert config_from_json(p) == c


def test_toml_round_trip(tmp_path) -> None:
    c = load_config("sim", sets=["mission.regions=6", "sim.scene=spot"])
    p = tmp_path / "c.toml"
    p.write_text(dump_toml(c))
    back = load_config(str(p), include_default=False)
    assert back == c
    assert back.mission.regions == 6 and back.sim.scene == "spot"


def test_overrides_order_flags_then_set() -> None:
    c = load_config("sim", overrides={"mission.regions": 8}, sets=["mission.regions=2"])
    assert c.mission.regions == 2
    c = load_config("sim", overrides={"mission.regions": 8, "mission.n_uavs": None})
    assert c.mission.regions == 8 and c.mission.n_uavs == 2  # None means "flag not given"


@pytest.mark.parametrize(
    ("expr", "field", "allowed"),
    [
        ("mission.regions=-3", "mission.regions", "greater than or equal to 1"),
        ("mission.n_uavs=3", "mission.n_uavs", "less than or equal to 2"),
        ("mission.positioning=gps", "mission.positioning", "'loco', 'optitrack' or 'sim'"),
        ("mission.altitude_m=abc", "mission.altitude_m", "valid number"),
        ("mission.delta_z_m=nan", "mission.delta_z_m", ""),
        ("sfm.workers=0", "sfm.workers", "greater than or equal to 1"),
        ("mission.camera.mode=ir", "mission.camera.mode", "'bw' or 'rgb'"),
        ("mission.camera.cx_px=9999", "mission.camera", "outside"),
        ("nerf.preset=huge", "nerf.preset", "'cpu', 'gpu' or 'test'"),
        ("planning.policy=random", "planning.policy", "'static', 'algorithm1' or 'gain'"),
        ("mission.uavs=[]", "mission.uavs", "at least 1"),
        ("mission.orbit_center_m=[1,2]", "mission.orbit_center_m", ""),
    ],
)
def test_invalid_values_give_one_line_naming_field_and_value(expr: str, field: str, allowed: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load_config("sim", sets=[expr])
    msg = ei.value.one_line()
    assert "\n" not in msg
    assert msg.startswith("invalid config: ")
    assert field in msg
    assert allowed in msg


def test_unknown_key_is_rejected() -> None:
    with pytest.raises(ConfigError, match="unknown key 'mission.regoins'"):
        load_config(sets=["mission.regoins=4"])
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(sets=["nosuchsection.x=1"])


def test_bad_uri_scheme_rejected() -> None:
    with pytest.raises(ConfigError, match=r"mission\.uavs\.0\.uri"):
        load_config("sim", sets=['mission.uavs=[{uri="http://x", aideck_host="h"}]'])


def test_n_uavs_cannot_exceed_configured_uavs() -> None:
    with pytest.raises(ConfigError, match="only 1 UAV"):
        load_config("sim", sets=['mission.uavs=[{uri="udp://127.0.0.1:19850", aideck_host="127.0.0.1"}]'])


def test_broken_toml_and_missing_file(tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[mission\nregions = 4")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(str(bad))
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(str(tmp_path / "nope.toml"))
    with pytest.raises(ConfigError, match="unknown config preset 'nope'"):
        load_config("nope")


def test_parse_set_value_types() -> None:
    assert parse_set("a.b=3") == (["a", "b"], 3)
    assert parse_set("a.b=0.5") == (["a", "b"], 0.5)
    assert parse_set("a.b=true") == (["a", "b"], True)
    assert parse_set("a.b=[1, 2]") == (["a", "b"], [1, 2])
    assert parse_set("a.b=spot") == (["a", "b"], "spot")
    with pytest.raises(ConfigError):
        parse_set("no-equals-sign")


def test_every_field_has_a_description() -> None:
    missing: list[str] = []

    def walk(model: type, prefix: str) -> None:
        for name, f in model.model_fields.items():
            if not f.description:
                missing.append(prefix + name)
            ann = f.annotation
            if isinstance(ann, type) and hasattr(ann, "model_fields"):
                walk(ann, prefix + name + ".")

    walk(N3drConfig, "")
    assert missing == []


def test_configs_dir_holds_the_four_presets() -> None:
    assert {p.stem for p in configs_dir().glob("*.toml")} >= set(PRESETS)


def test_config_dump_is_plain_json() -> None:
    data = json.loads(load_config("sim").model_dump_json())
    assert data["mission"]["regions"] == 4
