"""One config model: YAML validated with errors that name the field and the reason."""

from __future__ import annotations

import filecmp
from pathlib import Path

import pytest
import yaml

from atlas_cueing.config import ConfigError, default_config, load_config, parse_config
from tests.conftest import DEFAULT_CONFIG, ROOT, run_cli


def test_default_yaml_is_the_embedded_default():
    assert filecmp.cmp(DEFAULT_CONFIG, ROOT / "atlas_cueing" / "data" / "default.yaml", shallow=False)
    assert load_config(DEFAULT_CONFIG) == default_config()


@pytest.mark.parametrize("path", sorted(p for p in (ROOT / "configs").rglob("*.yaml") if p.name != "envelope.yaml"),
                         ids=lambda p: p.name)
def test_every_shipped_config_is_valid(path: Path):
    load_config(path)  # configs/envelope.yaml is the machine envelope: tests/test_envelope.py


def base() -> dict:
    return yaml.safe_load(DEFAULT_CONFIG.read_text())


def wheels_cfg(wheels: list[dict]) -> dict:
    return {"geometry": {"wheels": wheels}}


GOOD_WHEELS = [
    {"contact": [1.0, 0.0, 0.0], "drive": [0.0, 1.0, 0.0], "radius": 0.1},
    {"contact": [0.0, 1.0, 0.0], "drive": [0.0, 0.0, 1.0], "radius": 0.1},
    {"contact": [0.0, 0.0, 1.0], "drive": [1.0, 0.0, 0.0], "radius": 0.1},
]


def refused(data: dict) -> str:
    with pytest.raises(ConfigError) as ei:
        parse_config(data, "test.yaml")
    return str(ei.value)


def test_explicit_wheels_accepted():
    assert parse_config(wheels_cfg(GOOD_WHEELS)).geometry.n_wheels == 3


def test_contact_off_the_common_sphere_is_refused_with_the_wheel_index():
    w = [dict(x) for x in GOOD_WHEELS]
    w[2] = {**w[2], "contact": [0.0, 0.0, 1.2]}
    msg = refused(wheels_cfg(w))
    assert "geometry" in msg and "wheels[2]" in msg and "common sphere" in msg


def test_drive_not_tangent_is_refused_with_the_wheel_index():
    w = [dict(x) for x in GOOD_WHEELS]
    w[1] = {**w[1], "drive": [0.0, 1.0, 1.0]}
    msg = refused(wheels_cfg(w))
    assert "wheels[1]" in msg and "not tangent" in msg


def test_fewer_than_three_wheels_refused():
    assert "at least 3 wheels" in refused(wheels_cfg(GOOD_WHEELS[:2]))


def test_both_forms_refused():
    d = base()
    d["geometry"]["wheels"] = GOOD_WHEELS
    assert "exactly one of 'ring' or 'wheels'" in refused(d)


@pytest.mark.parametrize(
    ("mutate", "field", "words"),
    [
        (lambda d: d["geometry"]["ring"].update(rz=-0.1), "geometry.ring.rz", "greater than or equal to 0"),
        (lambda d: d["geometry"]["ring"].update(beta_deg=[0, 120]), "geometry.ring.beta_deg", "at least 3"),
        (lambda d: d["geometry"]["ring"].update(r1x="wide"), "geometry.ring.r1x", "valid number"),
        (lambda d: d["geometry"]["ring"].update(roller_angle_deg=120), "geometry.ring.roller_angle_deg", "90"),
        (lambda d: d["gantry"]["limits"].update(position_m=[1.0, 0.0, 0.5]), "gantry.limits.position_m.1",
         "greater than 0"),
        (lambda d: d["cueing"].update(mode="hexapod"), "cueing.mode", "classical"),
        (lambda d: d.update(colour="blue"), "colour", "Extra inputs are not permitted"),
        (lambda d: d["rates"].update(control_hz=float("nan")), "rates.control_hz", "finite"),
        (lambda d: d.update(platform_id="a b"), "platform_id", "pattern"),
    ],
)
def test_invalid_fields_are_named(mutate, field, words):
    d = base()
    mutate(d)
    msg = refused(d)
    assert field in msg and words in msg, msg


def test_cli_refuses_invalid_config_with_exit_2_and_writes_nothing(tmp_path: Path):
    d = base()
    d["geometry"]["ring"]["rz"] = -1
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(d))
    out = tmp_path / "sweep_out"
    r = run_cli("kinematics", "sweep", str(bad), "--out", str(out))
    assert r.returncode == 2
    assert "geometry.ring.rz" in r.stderr
    assert not out.exists()


def test_cli_refuses_unreadable_and_non_yaml(tmp_path: Path):
    r = run_cli("kinematics", "report", str(tmp_path / "missing.yaml"))
    assert r.returncode == 2 and "cannot read" in r.stderr
    p = tmp_path / "x.yaml"
    p.write_text("geometry: [unclosed\n")
    r = run_cli("kinematics", "report", str(p))
    assert r.returncode == 2 and "not valid YAML" in r.stderr


def test_a_drive_watchdog_shorter_than_three_control_periods_is_refused():
    from atlas_cueing.config import default_config

    data = default_config().model_dump(mode="json")
    data["rates"]["control_hz"] = 100
    data["stages"]["command_timeout_ms"] = 20
    with pytest.raises(ConfigError, match="command_timeout_ms"):
        parse_config(data)
    data["stages"]["command_timeout_ms"] = 30
    parse_config(data)


@pytest.mark.parametrize("value", [True, "0.5", "1e3", None])
def test_a_number_must_be_a_number(value):
    """No coercion: `true` or `"0.5"` for a gain is a mistake to name, not a 1.0 or a 0.5."""
    from atlas_cueing.config import default_config

    data = default_config().model_dump(mode="json")
    data["cueing"]["tilt"]["gain"] = value
    with pytest.raises(ConfigError, match=r"cueing\.tilt\.gain"):
        parse_config(data)
    data["cueing"]["tilt"]["gain"] = 1  # an integer is a number
    assert parse_config(data).cueing.tilt.gain == 1.0
