import pytest

from vo.camera import PinholeCamera
from vo.config import VOConfig
from vo.benchmark import HoverBenchConfig


@pytest.mark.parametrize("key,value", [("max_features", 0), ("pnp_reproj_px", -1.0), ("homography_ratio", 1.5),
                                       ("klt_window_px", 20), ("R_body_cam", [[1, 0, 0], [0, 1, 0], [0, 0, 2]])])
def test_vo_config_errors_name_the_key(key, value):
    with pytest.raises(ValueError, match=key):
        VOConfig(**{key: value})


def test_unknown_key_and_camera_validation():
    with pytest.raises(ValueError, match="max_feature"):
        VOConfig.from_dict({"max_feature": 10})
    with pytest.raises(ValueError, match="fx_px"):
        PinholeCamera(-1.0, 500.0, 320.0, 240.0)
    with pytest.raises(ValueError, match="distances_m"):
        HoverBenchConfig(distances_m=[2.0, -1.0])
