"""Shared command-line conventions: ``--help`` shows every option's default."""
from __future__ import annotations

import argparse


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions as written; each option's help ends with ``(default: X)`` unless its text already states
    the default or there is none (``None`` / ``False``: the option is off or derived, which the help says)."""

    def _get_help_string(self, action):
        h = action.help or ""
        if "%(default)" in h or "default" in h.lower() or not action.option_strings:
            return h
        if action.default is None or action.default is False or action.default == argparse.SUPPRESS:
            return h
        return h + " (default: %(default)s)"
