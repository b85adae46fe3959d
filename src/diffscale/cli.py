"""Command-line plumbing shared by the CLIs: one-line errors, argument types that validate at the door, and
``--help`` that shows every option's default.

Every CLI fails on bad input with exit status 2 and exactly one line on stderr, ``error: <what> = <value>:
<expected>``, before it computes or writes anything. :class:`ArgumentParser` gives argparse's own errors
(unknown flag, a value of the wrong type) that shape; the types below reject non-finite and out-of-range
numbers while parsing. :class:`HelpFormatter` (the parser's default ``formatter_class``) keeps descriptions
as written and ends each option's help with its default. numpy-free (``deploy/fly.py`` uses it on the drone).
"""
from __future__ import annotations

import argparse
import math
import sys

SEED_MAX = 2 ** 31 - 1
EXIT_ERROR = 2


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


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line ``error: ...`` (no usage block) and exit status ``exit_code`` (default 2);
    ``--help`` formatted by :class:`HelpFormatter` unless ``formatter_class`` is given."""

    def __init__(self, *args, exit_code: int = EXIT_ERROR, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        self.exit_code = exit_code

    def _get_values(self, action, arg_strings):
        # argparse drops a lone "--" value ("--episodes=--") and hands the action an empty list, unconverted
        if action.option_strings and action.nargs is None and arg_strings == ["--"]:
            raise argparse.ArgumentError(None, f"{'/'.join(action.option_strings)} = --: expected a value")
        return super()._get_values(action, arg_strings)

    def _get_value(self, action, arg_string):
        # "--episodes = 0: expected >= 1" (the value named as everywhere else), not "argument --episodes: ..."
        try:
            return super()._get_value(action, arg_string)
        except argparse.ArgumentError as e:
            flag = "/".join(action.option_strings) or action.dest
            raise argparse.ArgumentError(None, f"{flag} = {arg_string}: {e.message}") from None

    def error(self, message):
        self.exit(self.exit_code, f"error: {' '.join(str(message).split())} (see {self.prog} --help)\n")


def fail(message: str, code: int = EXIT_ERROR) -> int:
    """Print the one ``error:`` line (whitespace folded) and return ``code`` (for ``return fail(...)``)."""
    print(f"error: {' '.join(str(message).split())}", file=sys.stderr)
    return code


def number(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, integer: bool = False):
    """An argparse type: a finite number (an integer with ``integer``) in ``[lo, hi]`` (``(lo, hi]``)."""
    def parse(text: str):
        try:
            v = int(text) if integer else float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected {'an integer' if integer else 'a number'}") from None
        if not integer and not math.isfinite(v):
            raise argparse.ArgumentTypeError("expected a finite number")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise argparse.ArgumentTypeError(f"expected {'>' if lo_open else '>='} {lo!r}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"expected <= {hi!r}")
        return v
    parse.__name__ = "integer" if integer else "number"
    return parse


def count(lo: int = 1, hi: int | None = None):
    """An argparse type: an integer in ``[lo, hi]`` (episode counts, iterations)."""
    return number(lo, hi, integer=True)


seed = number(0, SEED_MAX, integer=True)
seed.__name__ = "seed"
