"""HTTP layer of the design service (FastAPI): schemas, routes, jobs and the result store."""
