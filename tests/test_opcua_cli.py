"""``edge certs create`` and ``edge validate`` on OPC UA configurations (no server needed)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from conftest import ROOT

from drivers.opcua_security import Pki, certificate_uris, load_certificate_file
from edge.cli import main

OPCUA_CFG = ROOT / "config" / "woodberry-opcua.yaml"


def test_certs_create_writes_the_pki_and_the_uri(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pki = tmp_path / "pki"
    assert main(["certs", "create", "--pki", str(pki), "--uri", "urn:plant-a:edge", "--days", "30"]) == 0
    layout = Pki(pki)
    cert, key = layout.own_pair("edge-controller")
    assert cert.is_file() and key.is_file() and (key.stat().st_mode & 0o077) == 0
    assert layout.trusted.is_dir() and layout.rejected.is_dir() and layout.issuers.is_dir()
    assert certificate_uris(load_certificate_file(cert)) == ["urn:plant-a:edge"]
    assert "application URI urn:plant-a:edge" in capsys.readouterr().out
    before = cert.read_bytes()
    assert main(["certs", "create", "--pki", str(pki)]) == 2  # never overwrites by accident
    assert "--force" in capsys.readouterr().err and cert.read_bytes() == before
    assert main(["certs", "create", "--pki", str(pki), "--force"]) == 0 and cert.read_bytes() != before


def test_validate_accepts_the_shipped_opcua_config(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate", str(OPCUA_CFG)]) == 0
    assert "OK (2 loops, 10 tags" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (("tags", "y1", "address"), "cannot read NodeId"),
        (("drivers", "plant", "options", "security"), "unknown security policy"),
        (("drivers", "plant", "options", "password"), "password: unknown key"),
    ],
)
def test_validate_reports_opcua_mistakes_with_their_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], change: tuple[str, ...], message: str
) -> None:
    data = yaml.safe_load(OPCUA_CFG.read_text(encoding="utf-8"))
    node = data
    for key in change[:-1]:
        node = node[key]
    node[change[-1]] = {"address": "WoodBerry.Y1", "security": "Basic128", "password": "in the yaml"}[change[-1]]
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and f"{path}:" in err, err
    assert "Traceback" not in err
