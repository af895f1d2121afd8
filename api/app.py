"""The FastAPI application: ``create_app(settings)``, and ``serve(settings)`` (uvicorn).

At start-up the catalog is recovered (jobs a killed server left queued or running are failed with
``service restarted``), the design workers are started and one Zenoh session is opened
(``settings.zenoh_mode``, its endpoints, multicast scouting off). At shutdown running jobs are failed with
``service stopped`` (workers stop at their next iterate, measurements' experiments are cancelled
on their stage) and the session is closed. No CORS
headers are sent (cross-origin browser calls are refused by the browser).
"""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI, HTTPException, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute
from stagehil import bus
from stagehil.api.deps import Service
from stagehil.api.jobs import DesignJobs, MeasurementJobs
from stagehil.api.routes import datasets, designs, health, stages
from stagehil.api.settings import Settings
from stagehil.api.store import Store
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

MULTIPART_OVERHEAD_BYTES = 64 * 1024  # allowed on top of the upload limit for the form's framing

DESCRIPTION = """
The HTTP face of stagehil: upload FRD and error-spectra datasets, run design jobs (the CCP engine
in worker processes), export the designed filters, measure on stages and install filters on them
over Zenoh. Every route except `/health` and these docs needs `Authorization: Bearer <token>`
when the server has a token (`STAGEHIL_API_TOKEN`). Errors are `{"detail": "..."}` naming what is
wrong and where.
"""


class BodyLimit:
    """ASGI middleware: refuse (413) a request body larger than ``limit`` bytes, by its
    Content-Length at once, or while it streams in."""

    def __init__(self, app, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        detail = f"request body larger than the limit of {self.limit} bytes (upload limit plus form framing)"
        for name, value in scope.get("headers", []):
            if name == b"content-length" and value.isdigit() and int(value) > self.limit:
                response = JSONResponse({"detail": detail}, status_code=413)
                return await response(scope, receive, send)
        seen = 0

        async def counted():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise HTTPException(413, detail)
            return message

        return await self.app(scope, counted, send)


async def method_not_allowed(request: Request, exc: StarletteHTTPException) -> Response:
    """405 with ``Allow`` listing every method of the path (not only those of the first route)."""
    if exc.status_code != 405:
        return await http_exception_handler(request, exc)
    methods: set[str] = set()
    for route in request.app.router.routes:
        if isinstance(route, APIRoute) and route.matches(request.scope)[0] != Match.NONE:
            methods |= route.methods
    return JSONResponse(
        {"detail": f"method {request.method} not allowed on {request.url.path}"},
        status_code=405,
        headers={"Allow": ", ".join(sorted(methods))},
    )


def start_service(settings: Settings) -> Service:
    """Open the catalog, recover it, start the workers and the Zenoh session."""
    import zenoh

    store = Store(settings.data_dir)
    store.recover()
    design_jobs = DesignJobs(store, settings.workers)
    design_jobs.warm_up()
    session = zenoh.open(bus.zenoh_config(settings.zenoh_mode, settings.listen, settings.connect))
    return Service(
        settings, store, design_jobs, MeasurementJobs(store, session, settings.measure_timeout_s), session
    )


def stop_service(svc: Service) -> None:
    svc.store.fail_active("service stopped")
    svc.measurements.shutdown()
    svc.designs.shutdown()
    svc.session.close()
    svc.store.close()


def create_app(settings: Settings) -> FastAPI:
    """The application for ``settings`` (its service starts with the ASGI lifespan)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.service = start_service(settings)
        try:
            yield
        finally:
            stop_service(app.state.service)

    app = FastAPI(
        title="stagehil design service",
        version=health.VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.add_exception_handler(StarletteHTTPException, method_not_allowed)
    app.add_middleware(BodyLimit, limit=settings.max_upload_bytes + MULTIPART_OVERHEAD_BYTES)
    for module in (health, datasets, designs, stages):
        app.include_router(module.router)
    return app


def serve(settings: Settings) -> None:
    """Run the service with uvicorn until SIGINT/SIGTERM."""
    import uvicorn

    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level="info",
        timeout_graceful_shutdown=5,
    )
