"""The README's headline table is what `wmrmoe report table` prints from the saved results."""

import pathlib
import re

import pytest

from wmrmoe_ray.report.table import TableError, main, results_table

ROOT = pathlib.Path(__file__).resolve().parents[1]
MARK = re.compile(r"<!-- wmrmoe report table (?P<dirs>[^>]*?) -->\n(?P<table>.*?)<!-- end of table -->", re.S)


def test_the_readme_table_equals_the_report_of_its_results():
    text = (ROOT / "README.md").read_text()
    found = list(MARK.finditer(text))
    assert len(found) == 1, "the README has one marked results table"
    dirs = [ROOT / d for d in found[0]["dirs"].split()]
    assert dirs and all(d.is_relative_to(ROOT / "results") for d in dirs)
    assert found[0]["table"] == results_table(dirs), "rebuild it: wmrmoe report table " + found[0]["dirs"]


def test_the_table_names_each_row_and_fails_on_a_missing_summary(tmp_path, capsys):
    table = results_table([ROOT / "results" / "idm-mobil-8-bank0"])
    assert "IDM-MOBIL (the rule expert alone) (8 eps, bank 0)" in table
    assert table.count("\n") == 3  # header, rule, one row
    with pytest.raises(TableError, match=r"summary\.json"):
        results_table([tmp_path])
    assert main([str(tmp_path)]) == 2 and "summary.json" in capsys.readouterr().err
