"""``hierface serve``'s one-line errors (no model needs to load for them)."""

from __future__ import annotations

import socket

from hierface.cli import main


def _one_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hierface: error: ") and "Traceback" not in err[0], err
    return err[0]


def test_port_in_use_is_refused_before_the_model_loads(tmp_path, capsys):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    try:
        assert main(["serve", str(tmp_path / "no_model"), "--port", str(port)]) != 0
        assert f"cannot listen on port {port}" in _one_error(capsys)
    finally:
        busy.close()


def test_bad_options(tmp_path, capsys):
    assert main(["serve", str(tmp_path), "--token", "short"]) != 0
    assert "token is too short" in _one_error(capsys)
    assert main(["serve", str(tmp_path), "--max-sessions", "0"]) != 0
    assert "--max-sessions" in _one_error(capsys)
    assert main(["serve", str(tmp_path / "missing"), "--port", "0"]) != 0
    assert "no such model directory" in _one_error(capsys)
