"""The case registry is the one place cases are defined: everything else derives from it."""
import math

import pytest

from controller.cases import CASES, case_title, make_controller
from controller.errors import ConfigError
from hil.commands.common import case_list, parse_cases
from hil.offline.metrics import PAPER_TABLE_II, Metrics
from hil.offline.report import table_ii


def test_the_cli_the_paper_rows_and_the_factory_all_come_from_the_registry():
    assert parse_cases("all") == sorted(CASES) and case_list() == f"1-{max(CASES)}"
    assert set(PAPER_TABLE_II) == {n for n, c in CASES.items() if c.paper_table_ii}
    for n in CASES:
        assert make_controller(n).name == f"case{n}"
    with pytest.raises(TypeError):
        CASES[6] = CASES[5]                         # read-only: no module-level mutable state


def test_a_recording_of_a_case_this_version_does_not_define_is_still_reported():
    with pytest.raises(ConfigError, match="unknown control case"):
        make_controller(9)
    m = Metrics(-0.01, 0.0, 0.03, 100.0, 0.1, 8.0, 0.0, (10.0, 15.0))
    text = table_ii({9: m})                         # hil report on an old/foreign run folder: no KeyError
    assert "not in this version" in text and "   -   " in text          # no paper row to compare with
    assert case_title(5) == "filtered sliding mode + DOB" and math.isnan(PAPER_TABLE_II.get(9, (math.nan,))[0])
