"""A real vehicle's serial MAVLink link (issue 19 item 5): ``pip install 'diffscale[deploy]'`` brings what it
imports, and a serial URL opens (here on a pseudo-terminal)."""
import importlib.metadata
import os
import re
from pathlib import Path

import pytest

from deploy import fly
from diffscale.config import tomllib

ROOT = Path(__file__).resolve().parents[2]


def test_the_deploy_extra_declares_what_a_serial_link_imports():
    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["deploy"]
    declared = {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower() for r in extra}
    # pymavlink opens serial links with `import serial`: the distribution that provides it must be declared
    providers = {d.lower() for d in importlib.metadata.packages_distributions().get("serial", [])}
    assert providers and providers & declared, (providers, sorted(declared))


def test_a_serial_url_passes_the_check_and_opens():
    master, slave = os.openpty()
    try:
        dev = os.ttyname(slave)
        fly.check_connect(f"{dev},57600")
        from pymavlink import mavutil
        conn = mavutil.mavlink_connection(dev, baud=57600)
        conn.close()
    finally:
        os.close(master)
        os.close(slave)
    with pytest.raises(ValueError, match="baud rate"):
        fly.check_connect(f"{dev},fast")
