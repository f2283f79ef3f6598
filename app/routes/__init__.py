"""HTTP routers of the API, all mounted under ``/api/v1`` by :func:`app.main.create_app`."""
