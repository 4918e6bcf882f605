"""``hierface serve``'s one-line errors (no model needs to load for them)."""

from __future__ import annotations

import socket

import pytest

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
    assert main(["serve", str(tmp_path), "--threads", "0"]) != 0
    assert "--threads" in _one_error(capsys)
    assert main(["serve", str(tmp_path / "missing"), "--port", "0"]) != 0
    assert "no such model directory" in _one_error(capsys)


def test_serve_holds_blas_and_opencv_to_one_thread(live_model_dir, monkeypatch, capsys):
    """Every session is a thread of its own: the server limits each BLAS pool and OpenCV to one thread."""
    import cv2
    from threadpoolctl import threadpool_info, threadpool_limits

    from hierface.web.server import WebServer

    seen = {}

    def fake_run(self):  # instead of serving: what the server's threads would run with
        seen["blas"] = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
        seen["opencv"] = cv2.getNumThreads()
        self.server_close()

    monkeypatch.setattr(WebServer, "run", fake_run)
    old_cv = cv2.getNumThreads()
    with threadpool_limits(limits=3):  # as if BLAS ran a thread per core on a 3-core machine
        cv2.setNumThreads(3)
        assert all(i["num_threads"] == 3 for i in threadpool_info() if i["user_api"] == "blas")
        try:
            assert main(["-q", "serve", str(live_model_dir), "--port", "0"]) == 0
        finally:
            cv2.setNumThreads(old_cv)
    assert "hierface live at" in capsys.readouterr().out
    assert seen["blas"] and set(seen["blas"].values()) == {1}, seen
    assert seen["opencv"] == 1


def test_hold_thread_budget_sets_and_restores():
    import cv2
    from threadpoolctl import threadpool_info, threadpool_limits

    from hierface.cluster.budget import hold_thread_budget

    old_cv = cv2.getNumThreads()
    with threadpool_limits(limits=2):
        try:
            limiter = hold_thread_budget(1)
            assert {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == {1}
            assert cv2.getNumThreads() == 1
            limiter.restore_original_limits()
            assert {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == {2}
        finally:
            cv2.setNumThreads(old_cv)
    with pytest.raises(ValueError, match="at least 1"):
        hold_thread_budget(0)
