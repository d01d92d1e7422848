"""Rig configuration: TOML validated with pydantic, one driver selected per device by name.

Example::

    [turntable]
    driver = "grbl"                  # or "sim"
    port = "/dev/ttyUSB0"            # any pyserial URL works too (socket://host:port)
    baudrate = 115200
    [arm]
    driver = "modbus"                # or "sim"
    url = "tcp://192.168.0.20:502"   # or "rtu:///dev/ttyUSB1?baudrate=19200"
    unit = 1
    limits_deg = [0, 80]
    [camera]
    driver = "opencv"                # or "sim"
    device = 0                       # index, /dev/videoN, or a video / image-sequence path
    [projector]
    driver = "framebuffer"           # or "sim"
    device = "/dev/fb0"
"""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from rig.errors import ConfigError
from rig.head import HeadGeometry

if TYPE_CHECKING:
    from rig.markers import MarkerField


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


Limits = tuple[float, float]


class _AxisBase(_Section):
    limits_deg: Limits | None = None
    move_timeout_s: float = Field(60.0, gt=0)

    @field_validator("limits_deg")
    @classmethod
    def _ordered(cls, v: Limits | None) -> Limits | None:
        if v is not None and not v[0] <= v[1]:
            raise ValueError(f"limits_deg {list(v)} must be [low, high] with low <= high")
        return v


class GrblTurntableConfig(_AxisBase):
    """A GRBL 1.1 controller driving the turntable's stepper as axis `axis` in degrees."""

    driver: Literal["grbl"]
    port: str
    baudrate: int = 115200
    axis: Literal["X", "Y", "Z", "A"] = "X"
    feed_deg_per_min: float = Field(3600.0, gt=0)
    banner_timeout_s: float = Field(5.0, gt=0)
    reply_timeout_s: float = Field(2.0, gt=0)
    poll_interval_s: float = Field(0.05, gt=0)


class SimAxisConfig(_AxisBase):
    """A simulated axis that moves with a trapezoidal velocity profile."""

    driver: Literal["sim"]
    speed_deg_s: float = Field(360.0, gt=0)
    accel_deg_s2: float = Field(3600.0, gt=0)


class ModbusRegisters(_Section):
    """Holding-register addresses of the arm drive (see README, "Arm register map")."""

    target: int = 0      # int32 (2 registers, high word first), 0.01°
    speed: int = 2       # uint16, 0.1 °/s
    command: int = 3     # 1 move, 2 home, 3 stop, 4 reset fault
    actual: int = 10     # int32 (2 registers, high word first), 0.01°
    status: int = 12     # bits: 0 ready, 1 moving, 2 homed, 3 fault, 4 limit
    fault: int = 13      # drive-specific fault code


class ModbusArmConfig(_AxisBase):
    """A Modbus TCP or RTU drive positioning the arm's elevation."""

    driver: Literal["modbus"]
    url: str
    unit: int = Field(1, ge=0, le=247)
    limits_deg: Limits | None = (0.0, 80.0)
    speed_deg_s: float = Field(20.0, gt=0)
    timeout_s: float = Field(1.0, gt=0)
    poll_interval_s: float = Field(0.05, gt=0)
    registers: ModbusRegisters = ModbusRegisters()


class SimArmConfig(SimAxisConfig):
    limits_deg: Limits | None = (0.0, 80.0)
    speed_deg_s: float = Field(60.0, gt=0)


class OpenCVCameraConfig(_Section):
    """OpenCV `VideoCapture`: a V4L2 device, a video file or an image sequence."""

    driver: Literal["opencv"]
    device: int | str = 0
    width: int | None = None
    height: int | None = None
    exposure_ms: float | None = None
    gain: float | None = None
    bit_depth: Literal[8, 16] = 8


class SimCameraConfig(_Section):
    driver: Literal["sim"]
    exposure_ms: float = Field(10.0, gt=0)
    gain: float = Field(1.0, gt=0)
    bit_depth: Literal[8, 10, 12, 16] = 8


class FramebufferProjectorConfig(_Section):
    """The Linux framebuffer: the projector as an HDMI display of a headless machine."""

    driver: Literal["framebuffer"]
    device: str = "/dev/fb0"
    # Geometry normally comes from sysfs / ioctl; give it here for a plain file.
    width: int | None = None
    height: int | None = None
    bits_per_pixel: Literal[16, 24, 32] | None = None


class SimProjectorConfig(_Section):
    driver: Literal["sim"]


class HeadConfig(_Section):
    """Mounting of camera and projector on the arm (simulated rigs use it to render)."""

    baseline_mm: float = Field(150.0, gt=0)
    radius_mm: float = Field(500.0, gt=0)
    centre_height_mm: float = 150.0
    resolution_scale: float = Field(1.0, gt=0, le=4)

    def geometry(self) -> HeadGeometry:
        g = HeadGeometry.default(self.baseline_mm, self.radius_mm, self.centre_height_mm)
        return g if self.resolution_scale == 1.0 else g.scaled(self.resolution_scale)


class SimSceneConfig(_Section):
    """What stands on a simulated turntable."""

    mesh: str | None = None          # path to a PLY / OBJ mesh in mm
    figure: str | None = None        # "BODY:POSE" of a procedural figure
    noise: bool = True               # read and shot noise on
    seed: int = 0
    print_markers: bool = False      # the table shows the rig's [markers] field (else plain grey)


class MarkersConfig(_Section):
    """The coded circle marker field printed on the turntable (`rig.markers`)."""

    file: str | None = None          # a field JSON (MarkerField.save); None: the standard field

    def field(self) -> "MarkerField":
        """The `rig.markers.MarkerField` this section names."""
        from rig.markers import MarkerField, standard_field

        return standard_field() if self.file is None else MarkerField.load(self.file)


TurntableConfig = Annotated[GrblTurntableConfig | SimAxisConfig, Field(discriminator="driver")]
ArmConfig = Annotated[ModbusArmConfig | SimArmConfig, Field(discriminator="driver")]
CameraConfig = Annotated[OpenCVCameraConfig | SimCameraConfig, Field(discriminator="driver")]
ProjectorConfig = Annotated[FramebufferProjectorConfig | SimProjectorConfig, Field(discriminator="driver")]


class RigDescription(_Section):
    """Everything known about a rig: its drivers, soft limits, head geometry and marker field."""

    turntable: TurntableConfig = SimAxisConfig(driver="sim")
    arm: ArmConfig = SimArmConfig(driver="sim")
    camera: CameraConfig = SimCameraConfig(driver="sim")
    projector: ProjectorConfig = SimProjectorConfig(driver="sim")
    head: HeadConfig = HeadConfig()
    markers: MarkersConfig = MarkersConfig()
    sim: SimSceneConfig = SimSceneConfig()

    @staticmethod
    def simulated(**sim: object) -> "RigDescription":
        """An all-simulated rig, e.g. ``RigDescription.simulated(figure="humanoid:tpose")``."""
        return RigDescription(sim=SimSceneConfig(**sim))

    @staticmethod
    def from_toml(text: str, source: str = "<string>") -> "RigDescription":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{source}: not valid TOML: {e}") from None
        try:
            return RigDescription.model_validate(data)
        except ValidationError as e:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in e.errors())
            raise ConfigError(f"{source}: {problems}") from None

    @staticmethod
    def load(path: str | Path) -> "RigDescription":
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as e:
            raise ConfigError(f"{path}: cannot read rig configuration: {e.strerror}") from None
        return RigDescription.from_toml(text, str(path))
