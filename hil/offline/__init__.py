"""Offline features: the simulator, Table II metrics, reports of recorded runs, benchmarks."""
