"""The virtual rig process's own configuration: the part of the experiment's TOML it needs
(the composition root, hil/config.py, builds it with `ExperimentConfig.rig_process()`), so the rig
depends on nothing of the controller side."""
from __future__ import annotations

from dataclasses import dataclass

from drivers.device_config import DeviceConfig
from drivers.protocol_v1.codec import ProtocolConfig
from runtime.config import RealtimeConfig, TelemetryConfig
from virtual_rig.drive import DriveConfig
from virtual_rig.plant import DisturbanceConfig, RigParams
from virtual_rig.sensors import EncoderConfig, PsdConfig


@dataclass(frozen=True)
class RigProcessConfig:
    rig: RigParams = RigParams()
    disturbances: DisturbanceConfig = DisturbanceConfig()
    encoder: EncoderConfig = EncoderConfig()
    psd: PsdConfig = PsdConfig()
    drive: DriveConfig = DriveConfig()
    protocol: ProtocolConfig = ProtocolConfig()
    device: DeviceConfig = DeviceConfig()        # the devices the rig plays (virtual_rig/nodes.py)
    realtime: RealtimeConfig = RealtimeConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    control_rate_hz: float = 1000.0              # lockstep: one plant step per control period
    sway_limit_deg: float = 20.0                 # the range a DBC angle signal must hold (drivers/dbc_sensor.py)

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate_hz
