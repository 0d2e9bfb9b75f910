"""The face: block (off unless configured, loopback unless allowed, security by name) and
the users file (salted hashes; ``edge face adduser``)."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from face_fixtures import config_text

from edge.cli import main
from edge.config import load_config
from edge.errors import ConfigError
from edge.face.users import read_users, verify_password


def _load(tmp_path: Path, extra: str = "") -> object:
    path = tmp_path / "cfg.yaml"
    path.write_text(config_text(tmp_path, extra), encoding="utf-8")
    return load_config(path)


def test_face_defaults_are_secure_and_local(tmp_path: Path) -> None:
    cfg = _load(tmp_path)
    face = cfg.face  # type: ignore[attr-defined]
    assert face.host == "127.0.0.1" and all("SignAndEncrypt" in s for s in face.security)
    assert face.heartbeat is None


def test_no_face_block_no_face(tmp_path: Path) -> None:
    text = config_text(tmp_path).split("face:")[0]
    path = tmp_path / "cfg.yaml"
    path.write_text(text, encoding="utf-8")
    assert load_config(path).face is None


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("host: 0.0.0.0", "not a loopback address"),
        ("security: [Basic128]", "unknown security policy"),
        ("shed: {nope: {on_shed: hold}}", "no loop named 'nope'"),
        ("heartbeat: {source: tag}", "needs 'tag'"),
        ("heartbeat: {source: tag, tag: missing}", "tag 'missing' is used but not defined"),
        ("shed: {top: {on_shed: value}}", "needs a finite 'value'"),
        ("password: secret", "unknown key"),
        ("heartbeat: {write_tag: u1}", "is a loop's output"),
        ("heartbeat: {write_tag: y1}", "must be defined with 'writable: true'"),
    ],
)
def test_face_config_errors_are_located(tmp_path: Path, extra: str, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        _load(tmp_path, extra)
    assert message in str(err.value) and "cfg.yaml:" in str(err.value)


def test_remote_host_needs_allow_remote(tmp_path: Path) -> None:
    cfg = _load(tmp_path, "host: 0.0.0.0\nallow_remote: true")
    assert cfg.face.host == "0.0.0.0"  # type: ignore[attr-defined]


def test_adduser_stores_a_salted_hash_read_from_stdin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    users = tmp_path / "users.txt"
    for name in ("ann", "bob"):
        monkeypatch.setattr("sys.stdin", io.StringIO("s3cret pass\n"))
        assert main(["face", "adduser", str(users), name, "--role", "operator"]) == 0
    text = users.read_text()
    assert "s3cret" not in text
    entries = read_users(users)
    assert entries["ann"].role == "operator" and entries["ann"].hash != entries["bob"].hash  # salted
    assert verify_password("s3cret pass", entries["ann"].hash) and not verify_password("s3cret", entries["ann"].hash)
    assert users.stat().st_mode & 0o077 == 0


def test_users_file_with_a_plain_password_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO("pw\n"))
    users = tmp_path / "users.txt"
    users.write_text("ann:operator:hunter2\n")
    with pytest.raises(ConfigError, match=r"users.txt:1: expected NAME:ROLE:scrypt"):
        read_users(users)
    # adding to it is refused with that one line too, and the file is left as it was
    assert main(["face", "adduser", str(users), "bob", "--role", "viewer"]) == 2
    assert "users.txt:1: expected NAME:ROLE:scrypt" in capsys.readouterr().err
    assert users.read_text() == "ann:operator:hunter2\n"
    with pytest.raises(SystemExit) as code:
        main(["face", "adduser", str(users), "bob", "--role", "boss"])
    assert code.value.code == 2 and "invalid choice" in capsys.readouterr().err
