"""`hil bench`'s summary and progress plan (the bench itself runs minutes: docs/performance.md)."""
import json
from pathlib import Path

from hil.offline.bench import stages, summary_table

ROOT = Path(__file__).resolve().parents[3]


def test_summary_table_gives_the_ratios_per_rate_from_a_recorded_bench():
    res = json.loads((ROOT / "docs" / "bench-results.json").read_text())
    text = summary_table(res)
    for rate, e in res["jitter"].items():
        line = next(s for s in text.splitlines() if s.strip().startswith(f"{rate}Hz"))
        assert str(e["p99_ratio_vs_stdlib_loop"]) in line and e["controller"]["result"] in line
    assert f"{res['lockstep']['x_real_time_median']}x real time" in text
    assert len(text.splitlines()) < 15                          # compact: the JSON has the rest


def test_the_progress_plan_covers_every_stage_with_its_expected_length():
    plan = stages(60.0, [1000.0, 2000.0])
    assert len(plan) == 3 + 4 * 2
    assert sum(s for _, s in plan) == 5 + 30 + 5 + 2 * (60 * 2 + 68 * 2)
