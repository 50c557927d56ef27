"""The perception's parameters: defaults, the TOML file, ``--set``, the command line's options,
in that order; every mistake a clear error naming the setting."""

from __future__ import annotations

from pathlib import Path

import pytest

from aapf_service.errors import ConfigError
from perception.__main__ import params_from_args, parser
from perception.config import load_frame_params
from perception.process import FrameParams

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"


def test_the_deploy_file_holds_the_defaults():
    """``deploy/perception.toml`` says its values are the defaults: they are."""
    assert load_frame_params("camera", "front", DEPLOY / "perception.toml") == FrameParams(
        "camera", "front"
    )


def test_the_command_line_overrides_set_which_overrides_the_file(tmp_path):
    file = tmp_path / "perception.toml"
    file.write_text(
        "[perception]\nttl = 1.0\n[cloud]\ncrop_min = [-1.0, -1.0, 0.05]\n"
        "[tracking]\nwindow = 4\nmax_speed = 3.0\n[model]\ntool_length = 0.2\n"
    )
    argv = ["--from-points", "lidar", "--config", str(file), "--set", "tracking.window=5"]
    params = params_from_args(parser().parse_args([*argv, "--ttl", "0.7", "--no-tracking"]))
    assert params.input == "points" and params.name == "lidar"
    assert params.ttl == 0.7  # the option over the file
    assert params.cloud.crop_min == (-1.0, -1.0, 0.05)  # the file over the default
    tracking = params.cloud.tracking
    assert tracking.window == 5 and tracking.max_speed == 3.0 and not tracking.enabled
    assert params.model.tool_length == 0.2 and params.model.layout == "paper"
    options = parser().parse_args(
        ["--from-camera", "front", "--crop-max", "1", "1", "1", "--track-window", "6"]
    )
    params = params_from_args(options)
    assert params.cloud.crop_max == (1.0, 1.0, 1.0) and params.cloud.tracking.window == 6


@pytest.mark.parametrize(
    "text, setting",
    [
        ("[camera]\nrate = 1\n", "camera"),
        ("[tracking]\nspeed = 1.0\n", "tracking.speed"),
        ("[tracking]\nwindow = 1\n", "tracking.window"),
        ("[cloud]\nspheres = 1\n", "cloud.spheres"),
        ("[perception]\nname = 'back'\n", "perception.name"),
        ("[spheres]\nvoxel_size = 'big'\n", "spheres.voxel_size"),
        ("tracking = 1\n", "tracking"),
        ("[tracking\n", "--config"),
    ],
)
def test_a_wrong_setting_is_an_error_naming_it(tmp_path, text, setting):
    file = tmp_path / "perception.toml"
    file.write_text(text)
    with pytest.raises(ConfigError) as error:
        load_frame_params("camera", "front", file)
    assert setting in str(error.value)


def test_a_missing_file_or_a_malformed_set_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match="--config"):
        load_frame_params("camera", "front", tmp_path / "none.toml")
    for item in ("tracking.window", "window=3", "camera.rate=3"):
        with pytest.raises(ConfigError, match="--set"):
            load_frame_params("camera", "front", overrides=[item])
