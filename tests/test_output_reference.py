"""The README's output reference is in step with the code: the columns and keys it documents are exactly
the ones the code writes (episodes.csv and summary.json of a real Monte-Carlo run, the flight log's columns;
the flight summary's keys: tests/deploy/test_deploy_flight_report.py)."""
import csv
import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_names(marker: str, readme: Path = ROOT / "README.md") -> list[str]:
    """The backticked names in the first column of the README table that follows ``<!-- marker -->``."""
    text = readme.read_text()
    tag = f"<!-- {marker} -->"
    assert tag in text, f"README has no table marked {tag}"
    rows = []
    for line in text[text.index(tag) + len(tag):].lstrip("\n").splitlines():
        if not line.startswith("|"):
            break
        rows.append(line)
    names = []
    for row in rows[2:]:                                  # header and the |---| line
        first = row.split("|")[1]
        names += re.findall(r"`([^`]+)`", first)
    assert names, f"empty table {tag}"
    assert len(names) == len(set(names)), f"{tag}: a name documented twice"
    return names


def test_episodes_csv_columns_are_documented(mc_run):
    with open(mc_run["out"] / "episodes.csv") as f:
        header = next(csv.reader(f))
    assert set(readme_names("episodes.csv")) == set(header)


def test_summary_json_keys_are_documented(mc_run):
    keys = json.loads((mc_run["out"] / "summary.json").read_text())
    assert set(readme_names("summary.json")) == set(keys)


def test_flight_log_columns_are_documented():
    from deploy.log import COLUMNS
    assert set(readme_names("flight_log.csv")) == set(COLUMNS)


def test_the_check_can_fail(tmp_path):
    """A README that misses a column or names one twice is caught."""
    text = (ROOT / "README.md").read_text()
    bad = tmp_path / "README.md"
    bad.write_text(text.replace("| `nan` | 0/1 | the state became non-finite |\n", "", 1))
    assert "nan" not in readme_names("episodes.csv", bad)
    bad.write_text(text.replace("| `nan` | 0/1 |", "| `nan`, `scale` | 0/1 |", 1))
    try:
        readme_names("episodes.csv", bad)
    except AssertionError as e:
        assert "twice" in str(e)
    else:
        raise AssertionError("a name documented twice was not caught")
