"""The controller process: the loop (`control.py`), the pure safety supervisor, the session that
wires a run (real-time set-up, recording, telemetry, the run folder) and bring-up (dry run, scan)."""
