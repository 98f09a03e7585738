"""`ammt key`, and real drivers refused without a pair key unless --insecure."""

from __future__ import annotations

import pytest

from bridge.app.cli import main
from bridge.wire.auth import load_key

CONFIGS = __import__("pathlib").Path(__file__).resolve().parents[2] / "configs"


def test_key_writes_a_private_key_and_refuses_to_overwrite(tmp_path, capsys):
    path = tmp_path / "pair.key"
    assert main(["key", "-o", str(path)]) == 0
    key = load_key(path)
    assert len(key) == 32 and (path.stat().st_mode & 0o077) == 0
    assert main(["key", "-o", str(path)]) == 2
    assert "exists" in capsys.readouterr().err
    assert load_key(path) == key
    assert main(["key", "-o", str(path), "--force"]) == 0
    assert load_key(path) != key


@pytest.mark.parametrize(
    "role,config", [("slave", "slave-iiwa.toml"), ("master", "master-delta3.toml")]
)
def test_real_drivers_need_a_key_or_insecure(role, config, tmp_path, capsys):
    rc = main([role, "-c", str(CONFIGS / config), "--no-log", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "no pair key" in err and "--insecure" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()  # refused before anything started
