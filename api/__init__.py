"""HTTP layer of the design service (FastAPI), a thin wrapper of the library.

- ``app``: ``create_app(settings)``, ``serve(settings)`` (uvicorn), start-up and shutdown;
- ``settings``: the one validated settings object (environment, then command line);
- ``routes``: one ``APIRouter`` per resource (health, datasets, designs, stages);
- ``schemas``: request (``...In``) and response (``...Out``) models;
- ``deps``: the service's parts for the routes, the bearer-token check;
- ``store``: the SQLite (WAL) catalog of datasets, jobs and deployments, files in the data dir;
- ``ingest``: kind detection and validation of dataset files with the library's readers;
- ``jobs``: design jobs in worker processes, measurement jobs on threads;
- ``stages``: the Zenoh side of ``/stages`` (liveliness, status, ``cmd/filter``).
"""
