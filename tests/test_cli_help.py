"""Every option of the user-facing commands has help text, shows its default in ``--help``, and no
description leaks reStructuredText markup."""
import argparse
import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


class _Parser(Exception):
    def __init__(self, parser):
        self.parser = parser


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(f"_cli_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _parser_of(main, monkeypatch):
    def grab(self, *a, **k):
        raise _Parser(self)
    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", grab)
    with pytest.raises(_Parser) as e:
        main()
    return e.value.parser


COMMANDS = {
    "sweeps/monte_carlo.py": lambda: _load(ROOT / "sweeps" / "monte_carlo.py").main([]),
    "sweeps/compare_estimators.py": lambda: _load(ROOT / "sweeps" / "compare_estimators.py").main([]),
    "sweeps/tune_thresholds.py": lambda: _load(ROOT / "sweeps" / "tune_thresholds.py").parse_args([]),
    "deploy/fly.py": lambda: __import__("deploy.fly", fromlist=["x"]).build_parser().parse_args([]),
    "python -m deploy.freeze": lambda: __import__("deploy.freeze", fromlist=["x"]).main([]),
    "python -m deploy.plot_log": lambda: __import__("deploy.plot_log", fromlist=["x"]).main([]),
    "python -m diffscale.report_check": lambda: __import__("diffscale.report_check", fromlist=["x"]).main([]),
}


@pytest.mark.parametrize("name", list(COMMANDS))
def test_help_shows_every_default(name, monkeypatch):
    p = _parser_of(COMMANDS[name], monkeypatch)
    text = p.format_help()
    assert "``" not in text and "::" not in text, "RST markup in --help"
    fmt = p._get_formatter()
    for a in p._actions:
        if isinstance(a, argparse._HelpAction) or not a.option_strings:
            continue
        assert a.help, f"{name} {a.option_strings[0]}: no help text"
        shown = fmt._expand_help(a) if a.help else ""
        if a.default not in (None, False) and a.default != argparse.SUPPRESS:
            # the default value itself, or the help says where it comes from
            val = ", ".join(map(str, a.default)) if isinstance(a.default, tuple) else str(a.default)
            assert val in shown or re.search(r"default[: ]", shown), f"{name} {a.option_strings[0]}: {shown!r}"
