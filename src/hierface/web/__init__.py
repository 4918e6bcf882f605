"""The one HTTP + WebSocket layer of hierface (starlette on uvicorn).

* :mod:`hierface.web.server` -- binding, limits and timeouts, running an app in a thread or the
  foreground (:class:`~hierface.web.server.WebServer`);
* :mod:`hierface.web.http` -- responses, security headers, bounded JSON bodies, errors;
* :mod:`hierface.web.auth` -- who may connect (localhost only, or a token).

The McGurk experiment (:mod:`hierface.mcgurk.server`) and ``hierface serve``
(:mod:`hierface.web.live_app`) are both starlette apps run by this layer.
"""
