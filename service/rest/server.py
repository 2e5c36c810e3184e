"""``serve``: the app under uvicorn, as ``shepherd serve`` runs it."""

from __future__ import annotations

from service.rest.app import create_app
from service.settings import ServiceSettings


def serve(settings: ServiceSettings) -> None:
    """Run the service until SIGINT or SIGTERM (uvicorn's graceful shutdown)."""
    import uvicorn

    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level="info",
        # A line per request would cost a page of live jobs, polled every 2 s, more than
        # its answers; errors and the service's own messages are still logged.
        access_log=False,
        # An open event stream would otherwise hold a graceful shutdown forever.
        timeout_graceful_shutdown=5,
    )
    try:
        uvicorn.Server(config).run()
    except SystemExit:
        # uvicorn exits on a failed startup, after logging it: a user error (the workers'
        # router's port taken) ends as the CLI's one line instead.
        error = getattr(app.state, "startup_error", None)
        if error is not None:
            raise error from None
        raise
