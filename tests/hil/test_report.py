"""`hil report A B`: two recorded runs side by side, differences checked against their result.json."""
import json
import re

from tests.hil.process.test_control import run_pair, write


def test_report_of_two_runs_prints_table_ii_side_by_side_with_differences(start_process, host_bus_args, tmp_path):
    cfg = write(tmp_path, "c.toml", "[trajectory]\nduration = 8.0\n")
    for case in (4, 5):
        ctl, _ = run_pair(start_process, [host_bus_args[0]], tmp_path, f"c{case}", case=case, config=cfg)
        assert ctl.p.returncode == 0, ctl.output
    rep = start_process("report", str(tmp_path / "c4"), str(tmp_path / "c5"), "--out", str(tmp_path / "cmp"))
    rep.p.wait(timeout=180)
    out = rep.stop()
    assert rep.p.returncode == 0, out
    m4, m5 = (json.loads((tmp_path / f"c{c}" / "result.json").read_text())["metrics"] for c in (4, 5))
    assert f"A = {tmp_path / 'c4'}  (case 4, completed)" in out and f"B = {tmp_path / 'c5'}  (case 5, completed)" in out
    line = next(s for s in out.splitlines() if s.startswith("sway_peak_to_peak [deg] "))
    nums = [float(v) for v in re.findall(r"[-+]?\d+\.?\d*(?:e[-+]?\d+)?", line.split("]", 1)[1])]
    assert nums[0] == float(f"{m4['sway_peak_to_peak']:.6g}") and nums[1] == float(f"{m5['sway_peak_to_peak']:.6g}")
    diff = m5["sway_peak_to_peak"] - m4["sway_peak_to_peak"]
    assert abs(nums[2] - diff) <= 0.01 * abs(diff) + 1e-12                  # printed to 3 digits
    assert (tmp_path / "cmp" / "fig_runs_compared.png").stat().st_size > 10_000
    # each run's report draws the current over the loop's timing, titled with what the run was
    assert (tmp_path / "c5" / "fig_timing.png").stat().st_size > 10_000
