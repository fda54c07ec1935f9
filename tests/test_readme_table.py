"""The README's headline table is what `wmrmoe report table` prints from the saved results."""

import json
import pathlib
import re
from pathlib import Path

import numpy as np
import pytest

from wmrmoe_ray.report.table import TableError, main, results_table

ROOT = pathlib.Path(__file__).resolve().parents[1]
MARK = re.compile(r"<!-- wmrmoe report table (?P<dirs>[^>]*?) -->\n(?P<table>.*?)<!-- end of table -->", re.S)


def test_the_readme_table_equals_the_report_of_its_results():
    text = (ROOT / "README.md").read_text()
    found = list(MARK.finditer(text))
    assert len(found) == 1, "the README has one marked results table"
    groups = [[ROOT / d for d in arg.split("+")] for arg in found[0]["dirs"].split()]
    assert groups and all(d.is_relative_to(ROOT / "results") for g in groups for d in g)
    dirs = [Path("+".join(map(str, g))) for g in groups]
    assert found[0]["table"] == results_table(dirs), "rebuild it: wmrmoe report table " + found[0]["dirs"]


def test_the_table_names_each_row_and_fails_on_a_missing_summary(tmp_path, capsys):
    table = results_table([ROOT / "results" / "idm-mobil-8-bank0"])
    assert "IDM-MOBIL (the rule expert alone) (8 eps, bank 0)" in table
    assert table.count("\n") == 3  # header, rule, one row
    with pytest.raises(TableError, match=r"summary\.json"):
        results_table([tmp_path])
    assert main([str(tmp_path)]) == 2 and "summary.json" in capsys.readouterr().err


def test_a_group_of_seeds_is_one_row_of_the_mean_and_std_over_them():
    a, b = ROOT / "results" / "c1-150k-medium", ROOT / "results" / "c2-150k-medium"
    table = results_table([Path(f"{a}+{b}")])
    sr = [json.loads((d / "summary.json").read_text())["medium"]["SR"]["mean"] for d in (a, b)]
    assert table.count("\n") == 3  # one row
    assert "(2 seeds, 100 eps each, bank 0, ± over seeds)" in table
    assert f"| {np.mean(sr):.1f} ± {np.std(sr):.1f} |" in table and abs(sr[0] - sr[1]) > 1
    with pytest.raises(TableError, match="share the episodes per density and the seed bank"):
        results_table([Path(f"{a}+{ROOT / 'results' / 'idm-mobil-8-bank0'}")])
    with pytest.raises(TableError, match="name different groups"):
        results_table([Path(f"{a}+{ROOT / 'results' / 's0-110k'}")])
