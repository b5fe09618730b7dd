"""The service's settings: flags over the environment over the defaults, each bad value named by its flag."""

from pathlib import Path

import pytest

from rig.sim.clock import ClockKind
from rig.service.errors import ServiceError
from rig.service.settings import DEFAULT_DATA_DIR, ServiceSettings


def test_the_defaults_bind_loopback_without_a_token():
    s = ServiceSettings.from_env({})
    assert (s.host, s.port, s.token, s.rig_config, s.clock) == ("127.0.0.1", 8000, None, None, ClockKind.realtime)
    assert s.data_dir == Path(DEFAULT_DATA_DIR).expanduser()


def test_flags_win_over_the_environment_and_an_empty_variable_is_unset():
    env = {"FACETRACK_TOKEN": "from-the-environment", "FACETRACK_DATA_DIR": "/srv/facetrack"}
    assert ServiceSettings.from_env(env).token == "from-the-environment"
    assert ServiceSettings.from_env(env, token="from-the-flag-1").token == "from-the-flag-1"
    assert ServiceSettings.from_env(env, data_dir=None).data_dir == Path("/srv/facetrack")
    assert ServiceSettings.from_env({"FACETRACK_TOKEN": ""}).token is None


@pytest.mark.parametrize("flags, message", [
    ({"port": 70000}, r"--port: input should be less than or equal to 65535, got 70000"),
    ({"token": "short"}, r"--token: expected at least 8 characters"),
    ({"clock": "sundial"}, r"--clock: input should be 'simulated' or 'realtime', got 'sundial'"),
])
def test_a_bad_flag_is_named(flags, message):
    with pytest.raises(ServiceError, match=message):
        ServiceSettings.from_env({}, **flags)


def test_settings_are_frozen():
    s = ServiceSettings.from_env({})
    with pytest.raises(ValueError):
        s.port = 1
