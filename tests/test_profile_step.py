"""sweeps/profile_step.py: variant parsing names the bad part; the dense and sparse mass-matrix
factorizations are the same physics (results agree), timed through bench.mjx_forward."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "sweeps"))
import profile_step  # noqa: E402


@pytest.mark.parametrize("bad", ["substeps=0", "unroll=x", "jacobian=lu", "eulerdamp=maybe", "speed=2"])
def test_bad_variant_is_named(bad):
    with pytest.raises(SystemExit, match=bad.replace("+", r"\+")):
        profile_step.parse_variant(bad)


def test_dense_and_sparse_variants_agree(tmp_path):
    assert profile_step.main(["--batch", "16", "--duration-s", "0.5", "--variants", "jacobian=dense,default",
                              "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "profile.json").read_text())
    dense, sparse = doc["rows"]
    assert dense["jacobian"] == "dense" and sparse["jacobian"] == "model" and dense["ticks"] == 50
    assert sparse["same_results"] is True and sparse["env_steps_per_s"] > 0
    assert doc["git_rev"] and doc["args"]["variants"] == "jacobian=dense,default"
