"""Who may use a hierface web app: a token, or (without one) this machine only."""

from __future__ import annotations

import hmac
import ipaddress

from starlette.requests import HTTPConnection

from hierface.web.http import RequestError


def is_loopback(host: str | None) -> bool:
    """True for 127.0.0.0/8, ::1 and IPv4-mapped loopback addresses (and the test client's "testclient")."""
    if host in ("testclient", "localhost"):
        return True
    try:
        ip = ipaddress.ip_address(host or "")
    except ValueError:
        return False
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback


def given_token(conn: HTTPConnection) -> str | None:
    """The token a request or WebSocket carries: ``?token=``, ``X-Token``/``X-Admin-Token`` or ``Bearer``."""
    tok = conn.query_params.get("token") or conn.headers.get("x-token") or conn.headers.get("x-admin-token")
    auth = conn.headers.get("authorization", "")
    if not tok and auth.lower().startswith("bearer "):
        tok = auth[7:].strip()
    return tok or None


def tokens_equal(given: str, expected: str) -> bool:
    """Constant-time comparison of two tokens."""
    return hmac.compare_digest(given.encode("utf-8", "replace"), expected.encode("utf-8"))


def check_token(conn: HTTPConnection, expected: str) -> None:
    """Raise 401 without a token, 403 with a wrong one."""
    tok = given_token(conn)
    if not tok:
        raise RequestError(401, "token required (?token=...)")
    if not tokens_equal(tok, expected):
        raise RequestError(403, "wrong token")


def check_access(conn: HTTPConnection, token: str | None) -> None:
    """With ``token``: the request must carry it; without: the client must be on this machine (403)."""
    if token is not None:
        check_token(conn, token)
        return
    host = conn.client.host if conn.client else None
    if not is_loopback(host):
        raise RequestError(403, "this server accepts only this machine; start it with --token to allow others")
