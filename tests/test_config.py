"""Rig configuration: the TOML of the README parses, bad values are named."""
import pytest

from rig.config import GrblTurntableConfig, ModbusArmConfig, RigDescription
from rig.errors import ConfigError

REAL_RIG = """
[turntable]
driver = "grbl"
port = "/dev/ttyUSB0"
baudrate = 115200
[arm]
driver = "modbus"
url = "tcp://192.168.0.20:502"
unit = 1
limits_deg = [0, 80]
[camera]
driver = "opencv"
device = 0
[projector]
driver = "framebuffer"
device = "/dev/fb0"
"""


def test_the_documented_real_rig_parses():
    d = RigDescription.from_toml(REAL_RIG)
    assert isinstance(d.turntable, GrblTurntableConfig) and d.turntable.baudrate == 115200
    assert isinstance(d.arm, ModbusArmConfig) and d.arm.limits_deg == (0.0, 80.0)
    assert d.arm.registers.actual == 10 and d.arm.registers.status == 12
    assert d.camera.device == 0 and d.projector.device == "/dev/fb0"


def test_an_empty_file_is_an_all_simulated_rig():
    d = RigDescription.from_toml("")
    assert {d.turntable.driver, d.arm.driver, d.camera.driver, d.projector.driver} == {"sim"}


@pytest.mark.parametrize("toml, where", [
    ('[turntable]\ndriver = "stepper"', "turntable"),
    ('[arm]\ndriver = "modbus"\nurl = "tcp://x:502"\nlimits_deg = [80, 0]', "arm.modbus.limits_deg"),
    ('[arm]\ndriver = "modbus"', "arm.modbus.url"),
    ('[camera]\ndriver = "opencv"\nexposure = 3', "camera.opencv.exposure"),
    ('[turntable]\ndriver = "grbl"\nport = "x"\nfeed_deg_per_min = -1', "turntable.grbl.feed_deg_per_min"),
    ('[head]\nradius_mm = 0', "head.radius_mm"),
])
def test_bad_values_name_the_key(toml, where):
    with pytest.raises(ConfigError) as e:
        RigDescription.from_toml(toml, "rig.toml")
    assert str(e.value).startswith("rig.toml: ") and where in str(e.value)


def test_broken_toml_and_missing_file_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        RigDescription.from_toml("[turntable\n")
    with pytest.raises(ConfigError, match="cannot read"):
        RigDescription.load(tmp_path / "absent.toml")
