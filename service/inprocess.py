"""The service in this process: the FastAPI app under uvicorn in a background thread.

``sqpd demo`` uses it when it is pointed at no running service. The app is the one ``sqpd serve``
runs (:func:`sqpd.service.app.create_app`); uvicorn binds 127.0.0.1 on a port the operating
system picks, and the context manager returns once ``GET /readyz`` answers 200 (models loaded and
warm)::

    with InProcessService(Settings(zenoh_enabled=False)) as service:
        print(service.url)  # http://127.0.0.1:<port>
"""

from __future__ import annotations

import threading
import time

import httpx
import uvicorn

from sqpd.service.app import create_app
from sqpd.service.engine import Engine
from sqpd.service.settings import Settings


class ServiceStartError(RuntimeError):
    """The in-process service stopped, timed out, or its models failed to load, before it was
    ready."""


class InProcessService:
    """A context manager serving ``create_app(settings)`` on ``127.0.0.1:<free port>``.

    The settings' host and port are not used: the server always binds loopback, port 0.

    Args:
        settings: the service settings (models folder, batching, Zenoh on or off, ...).
        ready_timeout_s: how long to wait for the models to load and warm up, seconds.
    """

    def __init__(self, settings: Settings, ready_timeout_s: float = 300.0) -> None:
        self.settings = settings
        self.ready_timeout_s = ready_timeout_s
        self.url = ""
        app = create_app(settings)
        self._engine: Engine = app.state.engine
        config = uvicorn.Config(
            app, host="127.0.0.1", port=0, log_level="warning", access_log=False, lifespan="on"
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run, name="sqpd-inprocess-service", daemon=True
        )

    def __enter__(self) -> InProcessService:
        self._thread.start()
        try:
            self._wait_started()
            self._wait_ready()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop uvicorn (the lifespan stops the engine) and join its thread."""
        self._server.should_exit = True
        if self._thread.is_alive():
            self._thread.join(30)

    def _wait_started(self) -> None:
        deadline = time.monotonic() + 30.0
        while not self._server.started:
            if not self._thread.is_alive():
                raise ServiceStartError("the in-process service stopped while starting")
            if time.monotonic() > deadline:
                raise ServiceStartError("the in-process service did not start within 30 s")
            time.sleep(0.02)
        port = self._server.servers[0].sockets[0].getsockname()[1]
        self.url = f"http://127.0.0.1:{port}"

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.ready_timeout_s
        with httpx.Client(timeout=2.0) as http:
            while True:
                if self._engine.load_error is not None:
                    raise ServiceStartError(f"the models failed to load: {self._engine.load_error}")
                try:
                    if http.get(f"{self.url}/readyz").status_code == 200:
                        return
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    raise ServiceStartError(
                        f"the in-process service was not ready within {self.ready_timeout_s} s"
                    )
                time.sleep(0.1)
