"""Provenance: the git revision every output directory carries."""
import re

from diffscale import io as dio


def test_git_rev_of_this_checkout_and_the_override(monkeypatch, tmp_path):
    monkeypatch.delenv("DIFFSCALE_GIT_REV", raising=False)
    assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?", dio.git_rev())
    assert dio.git_rev(tmp_path) == "unknown"                        # not a checkout
    monkeypatch.setenv("DIFFSCALE_GIT_REV", "722b6fa")               # a copied tree names its source revision
    assert dio.git_rev() == "722b6fa" and dio.git_rev(tmp_path) == "722b6fa"
