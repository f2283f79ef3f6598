"""HTTP routers of the API, all mounted under ``/api/v1`` by :func:`app.api.app.create_app`."""
