"""The live server fixture of the end-to-end tests, for the operations tests too."""

from tests.e2e.conftest import server

__all__ = ["server"]
