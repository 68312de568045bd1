"""Process infrastructure shared by the controller process and the virtual rig: real-time set-up,
off-cycle queues, telemetry over Zenoh, recording. Imports neither `hil` nor `virtual_rig`."""
