"""Parameters: defaults <- TOML file <- command line, and clear errors."""

from __future__ import annotations

import pytest

from aapf_service.config import ServiceConfig, load_config
from aapf_service.errors import ConfigError


def test_defaults_are_valid_and_step_period_follows_the_loop():
    config = ServiceConfig()
    assert config.loop.rate == 125.0
    assert config.step.period == pytest.approx(1 / 125)
    assert config.zenoh.ns == "ur5"
    assert config.method.attraction_mapping == "dls"


def test_file_then_command_line(tmp_path):
    path = tmp_path / "cell.toml"
    path.write_text(
        "[loop]\nrate = 500\nrequired_sources = ['camera']\n"
        "[limits]\nmax_velocity = [0.5, 0.5, 0.5, 1.0, 1.0, 1.0]\n"
        "[fields]\nattractive_gain = 400.0\n"
        "[zenoh]\nns = 'cell_a'\nconnect = ['tcp/127.0.0.1:7500']\n"
    )
    config = load_config(path, ["loop.rate=250", "fields.repulsive_gain=1e-4"])
    assert config.loop.rate == 250.0
    assert config.step.period == pytest.approx(1 / 250)
    assert config.loop.required_sources == ("camera",)
    assert config.limits.max_velocity == (0.5, 0.5, 0.5, 1.0, 1.0, 1.0)
    assert config.fields.attractive_gain == 400.0
    assert config.fields.repulsive_gain == 1e-4
    assert config.zenoh.ns == "cell_a" and config.zenoh.connect == ("tcp/127.0.0.1:7500",)
    assert config.as_dict()["loop"]["rate"] == 250.0


@pytest.mark.parametrize(
    ("text", "overrides", "name"),
    [
        ("[loop]\nrate = 5000\n", [], "loop.rate"),
        ("[loop]\nspeed = 1\n", [], "loop.speed"),
        ("[nonsense]\na = 1\n", [], "nonsense"),
        ("", ["loop.rate=fast"], "loop.rate"),
        ("", ["rate=5"], "--set"),
        ("", ["method.step_rule=sometimes"], "method.step_rule"),
        ("[loop]\nstate_timeout = 3.0\n", [], "loop.fault_timeout"),
        ("not toml [", [], "--config"),
        ("[clearance]\ndamper_margin = 0.003\n", [], "clearance.damper_margin"),
        ("", ["clearance.damper_margin=-0.001"], "clearance.damper_margin"),
    ],
)
def test_errors_name_the_parameter(tmp_path, text, overrides, name):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as error:
        load_config(path, overrides)
    assert error.value.name == name


def test_missing_file():
    with pytest.raises(ConfigError, match="--config"):
        load_config("/nonexistent/cell.toml")


def test_the_step_period_is_the_loops_and_cannot_be_set_on_its_own():
    with pytest.raises(ConfigError, match=r"step\.period.*loop\.rate"):
        load_config(None, ["step.period=0.002"])
    assert load_config(None, ["loop.rate=500"]).step.period == pytest.approx(0.002)


def test_a_process_given_listen_without_a_mode_is_a_peer():
    from aapf_service.session import DEFAULT_ENDPOINT, ZenohOptions, client_options

    default = client_options(ZenohOptions())
    assert default.mode == "client" and default.connect == (DEFAULT_ENDPOINT,)
    listening = client_options(ZenohOptions(listen=("tcp/127.0.0.1:7600",)))
    assert listening.mode == "peer" and listening.connect == ()
    assert client_options(ZenohOptions(listen=("tcp/127.0.0.1:7600",), mode="router")).mode == (
        "router"
    )
