"""The kinematics CLI contract, run as the installed console script."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from tests.conftest import DEFAULT_CONFIG, cli, run_cli

KEYS = {"n_wheels", "jacobian", "inverse_jacobian", "det", "condition_number", "singular",
        "singularity_reasons", "paper"}


def test_report_json_contract(paper45_yaml: Path):
    r = run_cli("kinematics", "report", str(paper45_yaml), "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert set(rep) == KEYS
    assert rep["n_wheels"] == 3 and rep["singular"] is False and rep["singularity_reasons"] == []
    assert len(rep["jacobian"]) == 3 and len(rep["jacobian"][0]) == 3
    assert len(rep["inverse_jacobian"]) == 3 and len(rep["inverse_jacobian"][0]) == 3
    assert rep["det"] == pytest.approx(1.088662e-3, rel=1e-6)
    assert rep["paper"]["det"] == pytest.approx(9.185587e-4, rel=1e-6)
    assert set(rep["paper"]) == {"jacobian", "inverse_jacobian", "det"}


def test_report_readable_table():
    r = cli("kinematics", "report", str(DEFAULT_CONFIG))
    assert r.returncode == 0 and "condition number" in r.stdout


def test_wheel_speeds_json(paper45_yaml: Path):
    r = cli("kinematics", "wheel-speeds", str(paper45_yaml), "--omega", "0.1,-0.2,0.3", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["wheel_speeds"] == pytest.approx([-2.828427, -2.992512, -0.543022], abs=1e-6)
    assert out["paper_wheel_speeds"] == pytest.approx([-2.357023, -2.575802, 0.690184], abs=1e-6)


def test_wheel_speeds_bad_omega_exit_2(paper45_yaml: Path):
    r = cli("kinematics", "wheel-speeds", str(paper45_yaml), "--omega", "1,2", "--json")
    assert r.returncode == 2 and "--omega" in r.stderr


@pytest.mark.parametrize("omega", ["-0.5,0.2,0.1", "-.5,-0.2,-0.1"])
def test_wheel_speeds_take_a_negative_first_component(paper45_yaml: Path, omega: str):
    """A value starting with a minus sign is a vector, not an option (issue 10)."""
    r = cli("kinematics", "wheel-speeds", str(paper45_yaml), "--omega", omega, "--json")
    assert r.returncode == 0, r.stderr
    same = cli("kinematics", "wheel-speeds", str(paper45_yaml), f"--omega={omega}", "--json")
    assert json.loads(r.stdout) == json.loads(same.stdout)
    assert any(abs(x) > 0 for x in json.loads(r.stdout)["wheel_speeds"])


@pytest.mark.parametrize("omega", ["a,b,c", "-0.5,x,0.1", "1,,2", "nan,0,0"])
def test_an_unreadable_vector_is_one_line_naming_the_option(paper45_yaml: Path, omega: str):
    r = cli("kinematics", "wheel-speeds", str(paper45_yaml), "--omega", omega)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--omega" in lines[0] and repr(omega) in lines[0], r.stderr


def test_four_wheel_report_has_no_det_and_no_paper(tmp_path: Path):
    s = 1 / math.sqrt(2)
    p = tmp_path / "four.yaml"
    p.write_text(
        "geometry:\n  wheels:\n"
        f"    - {{contact: [{s}, 0, {-s}], drive: [0, 1, 0], radius: 0.1, roller_angle_deg: 45}}\n"
        f"    - {{contact: [0, {s}, {-s}], drive: [-1, 0, 0], radius: 0.1, roller_angle_deg: 45}}\n"
        f"    - {{contact: [{-s}, 0, {-s}], drive: [0, -1, 0], radius: 0.1, roller_angle_deg: 45}}\n"
        f"    - {{contact: [0, {-s}, {-s}], drive: [1, 0, 0], radius: 0.1, roller_angle_deg: 45}}\n"
    )
    rep = json.loads(cli("kinematics", "report", str(p), "--json").stdout)
    assert rep["n_wheels"] == 4 and rep["det"] is None and rep["paper"] is None
    assert len(rep["jacobian"]) == 3 and len(rep["jacobian"][0]) == 4
    assert len(rep["inverse_jacobian"]) == 4


def test_singular_geometry_reported_not_crashed(tmp_path: Path):
    p = tmp_path / "eq.yaml"
    p.write_text("geometry:\n  ring: {beta_deg: [0, 120, 240], r1x: 1.0, r1z: 0.0, rz: 0.1}\n")
    r = cli("kinematics", "report", str(p), "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["singular"] is True and rep["jacobian"] is None
    assert any("equator" in s for s in rep["singularity_reasons"])
    assert rep["paper"]["inverse_jacobian"] is None


def test_sweep_writes_csv_and_png(tmp_path: Path, paper45_yaml: Path):
    r = cli("kinematics", "sweep", str(paper45_yaml), "--out", str(tmp_path / "sw"), "--points", "12")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((tmp_path / "sw" / "sweep.csv").open()))
    png = (tmp_path / "sw" / "sweep.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    iso = min(rows, key=lambda r: abs(float(r["latitude_deg"]) - 54.7356))
    assert float(iso["paper_worst_direction_error_deg"]) < 1e-4
    assert float(iso["condition_number_exact"]) == pytest.approx(1.0, abs=1e-6)
    assert max(float(r["paper_worst_direction_error_deg"]) for r in rows) > 40
