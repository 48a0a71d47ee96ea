"""The registry database: what exists (policies, datasets, stages, ...) and how it links together.

Shared by the API and the worker; schema changes go through Alembic revisions in ``migrations/``.
"""
