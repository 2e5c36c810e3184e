"""Where the service's token comes from, and settings refused at start naming the field."""

import stat

import pytest

from agent.config import ConfigError
from service.settings import ServiceSettings, read_token, service_token


def test_serve_makes_a_private_token_file_that_the_cli_then_reads(tmp_path, monkeypatch):
    monkeypatch.delenv("SHEPHERD_TOKEN", raising=False)
    monkeypatch.setenv("SHEPHERD_HOME", str(tmp_path / "home"))
    assert read_token() is None
    token = service_token(None, tmp_path / "home")
    path = tmp_path / "home" / "token"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and len(token) >= 32
    assert read_token() == token  # the CLI's default: $SHEPHERD_HOME/token
    assert service_token(None, tmp_path / "home") == token  # kept across restarts
    monkeypatch.setenv("SHEPHERD_TOKEN", "from-env")
    assert read_token() == "from-env" and service_token(None, tmp_path / "home") == "from-env"


def test_a_named_token_file_must_exist(tmp_path, monkeypatch):
    monkeypatch.delenv("SHEPHERD_TOKEN", raising=False)
    with pytest.raises(ConfigError, match="token file '.*missing' does not exist"):
        service_token(tmp_path / "missing", tmp_path)


def test_bad_settings_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match="service settings: max_jobs: Input should be greater"):
        ServiceSettings.build(data_dir=tmp_path, token="t", max_jobs=-1)
    with pytest.raises(ConfigError, match="port: Input should be less than or equal to 65535"):
        ServiceSettings.build(data_dir=tmp_path, token="t", port=70000)
