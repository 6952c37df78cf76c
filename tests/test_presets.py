"""The shipped parameter presets in data/params/ load, validate and are ordered sensibly."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from strapnav.params import FilterParams

PRESETS = Path(__file__).resolve().parents[1] / "data" / "params"
NAMES = ("multirotor", "fixedwing", "telemetry_lowrate")

# MPU-6000 data sheet (PS-MPU-6000A-00 rev 3.4): gyro rate noise density 0.005 deg/s/sqrt(Hz),
# accelerometer 400 ug/sqrt(Hz). No filter process noise should be below the sensor floor.
GYRO_FLOOR = math.radians(0.005)
ACCEL_FLOOR = 400e-6 * 9.80665


@pytest.mark.parametrize("name", NAMES)
def test_preset_loads_validates_and_round_trips(name, tmp_path):
    path = PRESETS / f"{name}.toml"
    text = path.read_text()
    assert text.startswith("# strapnav preset:"), "comment on the numbers' origin at the top"
    assert "sqrt(Hz)" in text and ("EK3_" in text or "EK2_" in text)
    p = FilterParams.load(path).validate(str(path))
    assert p != FilterParams()  # a preset that changes nothing is not a preset
    p.save(tmp_path / "again.toml", header=f"copy of {name}")
    assert FilterParams.load(tmp_path / "again.toml") == p
    assert p.imu.gyro_noise > GYRO_FLOOR and p.imu.accel_noise > ACCEL_FLOOR


def test_lowrate_preset_has_larger_motion_and_noise_terms():
    multi = FilterParams.load(PRESETS / "multirotor.toml").imu
    wing = FilterParams.load(PRESETS / "fixedwing.toml").imu
    low = FilterParams.load(PRESETS / "telemetry_lowrate.toml").imu
    assert low.accel_motion > wing.accel_motion > multi.accel_motion
    assert low.gyro_motion > wing.gyro_motion > multi.gyro_motion
    # aliased vibration per sample grows as the log rate drops
    assert low.accel_noise > multi.accel_noise and low.gyro_noise > multi.gyro_noise


#: not a vehicle preset: the candidate GPS defaults of issue 9 (scripts/gps_nis_study.py)
RECOMMENDED = "recommended_gps"


def test_only_expected_presets_ship():
    assert sorted(p.stem for p in PRESETS.glob("*.toml")) == sorted((*NAMES, RECOMMENDED))


def test_recommended_gps_file_changes_only_the_gps_model():
    p = FilterParams.load(PRESETS / f"{RECOMMENDED}.toml")
    d = FilterParams()
    assert p.gps != d.gps
    assert (p.imu, p.mag, p.baro, p.init) == (d.imu, d.mag, d.baro, d.init)
    # the white part and the wander per 0.2 s fix both smaller than today's (issue 9)
    assert p.gps.pos_scale < d.gps.pos_scale
    assert p.gps.bias_sigma_h**2 / p.gps.bias_tau_s < d.gps.bias_sigma_h**2 / d.gps.bias_tau_s
