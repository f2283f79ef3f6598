"""Persistence: SQLAlchemy 2 models and engine/session factories (SQLite and PostgreSQL)."""
