"""The one settings class: environment names, defaults, and clear refusals."""

from __future__ import annotations

import pytest

from api.core.settings import SettingsError, load_settings


def test_defaults_and_the_unprefixed_urls(monkeypatch, tmp_path):
    monkeypatch.delenv("DATABASE_URL", raising=False)
    monkeypatch.setenv("FITE_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("REDIS_URL", "redis://127.0.0.1:6379/3")
    s = load_settings()
    assert s.upload_limit_bytes == 512 * 1024 * 1024
    assert s.sqlalchemy_url == f"sqlite:///{(tmp_path / 'fite.db').resolve()}"
    assert s.redis_url == "redis://127.0.0.1:6379/3"
    monkeypatch.setenv("DATABASE_URL", "postgresql://u@h/db")
    assert load_settings().sqlalchemy_url == "postgresql+psycopg://u@h/db"


def test_lists_and_maps_from_the_environment(monkeypatch, tmp_path):
    model = tmp_path / "smpl.npz"
    model.write_bytes(b"x")
    monkeypatch.setenv("FITE_CORS_ORIGINS", "http://a.example, http://b.example")
    monkeypatch.setenv("FITE_BODY_MODELS", f'{{"smpl": "{model}"}}')
    s = load_settings()
    assert s.cors_origins == ["http://a.example", "http://b.example"]
    assert s.body_models == {"smpl": model}


@pytest.mark.parametrize(
    ("name", "value", "says"),
    [
        ("FITE_UPLOAD_LIMIT_MB", "-1", "FITE_UPLOAD_LIMIT_MB"),
        ("FITE_UPLOAD_LIMIT_MB", "lots", "FITE_UPLOAD_LIMIT_MB"),
        ("DATABASE_URL", "mysql://x/y", "accepted: sqlite:// or postgresql://"),
        ("REDIS_URL", "http://x", "redis://"),
        ("FITE_BODY_MODELS", "{not json", "FITE_BODY_MODELS"),
        ("FITE_BODY_MODELS", '{"smpl": "/nonexistent.pkl"}', "does not exist"),
        ("FITE_BODY_MODELS", '{"default": "/x.npz"}', "built-in body"),
    ],
)
def test_a_bad_setting_is_refused_naming_the_variable(monkeypatch, name, value, says):
    monkeypatch.setenv(name, value)
    with pytest.raises(SettingsError, match="invalid configuration") as info:
        load_settings()
    assert says in str(info.value)


def test_a_missing_broker_says_how_to_get_one(monkeypatch):
    monkeypatch.delenv("REDIS_URL", raising=False)
    monkeypatch.delenv("FITE_REDIS_URL", raising=False)
    with pytest.raises(SettingsError, match="REDIS_URL is not set"):
        load_settings().require_redis()


def test_the_default_visibility_timeout_outlasts_every_job(monkeypatch):
    """Redis must never hand a running job to a second worker: unset, the timeout follows the longest
    job time limit (the avatar's 8 h by default, or a longer one that a deployment sets)."""
    monkeypatch.delenv("FITE_VISIBILITY_TIMEOUT_S", raising=False)
    s = load_settings()
    assert s.redelivery_after_s == 8 * 3600 + 1800
    assert s.redelivery_after_s > max(s.time_limits().values())
    monkeypatch.setenv("FITE_TIME_LIMIT_TEMPLATE_S", str(12 * 3600))
    assert load_settings().redelivery_after_s == 12 * 3600 + 1800
    monkeypatch.setenv("FITE_VISIBILITY_TIMEOUT_S", "3")  # a test's quick redelivery stays possible
    assert load_settings().redelivery_after_s == 3
