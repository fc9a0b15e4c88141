"""The service's command line around serving: first-start key, settings, key management."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.__main__ import _first_key, main
from service.server.settings import Settings, SettingsError, settings_from
from service.store import Role, SqliteStore


def test_a_fresh_data_directory_gets_one_admin_key_shown_once(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    store = SqliteStore(tmp_path)
    try:
        _first_key(store, Settings(data_dir=tmp_path))
        path = tmp_path / "first-admin-key.txt"  # owner-only; stdout names the file, not the key
        key = path.read_text(encoding="utf-8").strip()
        assert (path.stat().st_mode & 0o777) == 0o600
        out = capsys.readouterr().out
        assert str(path) in out and key not in out
        record = store.verify_api_key(key)
        assert record is not None and record.role is Role.ADMIN
        _first_key(store, Settings(data_dir=tmp_path))
        assert capsys.readouterr().out == "", "only when no key exists"
    finally:
        store.close()


def test_keys_command_creates_lists_and_revokes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["keys", "create", "--role", "clinician", "--name", "Dr A", "--data-dir", str(tmp_path)]) == 0
    key = capsys.readouterr().out.strip().splitlines()[-1]
    assert main(["keys", "list", "--data-dir", str(tmp_path)]) == 0
    listing = capsys.readouterr().out
    key_id = key.split("_")[1]
    assert key_id in listing and "clinician" in listing and "active" in listing and key not in listing
    assert main(["keys", "revoke", key_id, "--data-dir", str(tmp_path)]) == 0
    store = SqliteStore(tmp_path)
    try:
        assert store.verify_api_key(key) is None
    finally:
        store.close()


def test_settings_from_flags_and_environment_with_clear_errors() -> None:
    env = {"JOINTANGLES_PORT": "8100", "JOINTANGLES_ALLOWED_ORIGINS": "https://a, https://b"}
    s = settings_from(None, env=env)
    assert s.port == 8100 and s.allowed_origins == ("https://a", "https://b")
    with pytest.raises(SettingsError, match="port: cannot read 'eighty' as int"):
        settings_from(None, env={"JOINTANGLES_PORT": "eighty"})
    with pytest.raises(SettingsError, match=r"no_auth: refused with host '0\.0\.0\.0'"):
        Settings(host="0.0.0.0", no_auth=True)
    with pytest.raises(SettingsError, match="filter/cutoff_hz"):
        Settings(cutoff_hz=-1.0)


def test_check_config_prints_the_settings(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--check-config", "--port", "8123", "--source", "demo"]) == 0
    out = capsys.readouterr().out
    assert "port = 8123" in out and "host = 127.0.0.1" in out and "source = demo" in out


def test_the_console_refuses_a_push_source_nothing_feeds(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["run", "--source", "push"])
    assert exit_.value.code == 2 and "/ws/camera" in capsys.readouterr().err


def test_the_keys_command_needs_only_the_data_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """A container sets host 0.0.0.0 with no public URL: the server refuses that, the key command must not."""
    monkeypatch.setenv("JOINTANGLES_HOST", "0.0.0.0")
    monkeypatch.setenv("JOINTANGLES_DATA_DIR", str(tmp_path))
    assert main(["keys", "create", "--role", "admin", "--name", "ops"]) == 0
    assert "jak_" in capsys.readouterr().out
    assert SqliteStore(tmp_path).list_api_keys()[0].name == "ops"
