"""``ftc serve``: run the controller service (uvicorn, one worker -- the controller is stateful)."""

from __future__ import annotations

import logging
from typing import Annotated

import typer

from service.settings import get_settings

#: WebSocket frames may be this many times the HTTP body limit; the stream itself answers a larger-than-
#: limit step with an error message instead of dropping the connection.
WS_FRAME_FACTOR = 4


def register(app: typer.Typer) -> None:
    """Add the ``serve`` command to the ``ftc`` app."""

    @app.command("serve")
    def serve(
        host: Annotated[
            str | None, typer.Option(help="Interface to listen on (default FTC_HOST, 127.0.0.1).")
        ] = None,
        port: Annotated[
            int | None, typer.Option(min=1, max=65535, help="TCP port (default FTC_PORT, 8000).")
        ] = None,
    ) -> None:
        """Serve the controller API: streaming control, fault events, the policy library."""
        import uvicorn

        from library_store.errors import SchemaNotAtHeadError
        from library_store.store import LibraryStore
        from service.api.main import create_app
        from service.logs import configure_logging

        settings = get_settings()
        configure_logging(settings.log_level, settings.log_format)
        logging.getLogger("alembic").setLevel(logging.WARNING)  # its revision check is not news
        url = settings.resolved_database_url()
        try:
            LibraryStore.open(url).close()  # refuse now, with one line, rather than from the lifespan
        except SchemaNotAtHeadError as exc:
            typer.echo(f"ftc serve: {exc}", err=True)
            raise typer.Exit(code=1) from None
        application = create_app(settings)
        uvicorn.run(
            application,
            host=host or settings.host,
            port=port or settings.port,
            workers=1,
            log_level=settings.log_level.lower(),
            ws_max_size=settings.max_body_bytes * WS_FRAME_FACTOR,
            access_log=False,  # one line per control step would swamp the log
            log_config=None,  # uvicorn's loggers propagate to ours: one format (FTC_LOG_FORMAT) for all
            # control messages are ~200 bytes: compressing them costs more than it saves on loopback/LAN
            ws_per_message_deflate=False,
        )
