"""The HTTP API: the FastAPI application (which creates and closes the process resources), its
dependencies, paging and routers."""
