"""The registry database: what exists (policies, datasets, stages, ...) and how it links together,
one module per aggregate (policies, datasets, stages, modules, jobs, evaluations, keys, audit,
dashboard_sessions, leases, idempotency), beside the tables (models), what every job's row shares
(transitions), policy versions and export archives. Nothing outside this package writes a query.

Shared by the API and the worker; schema changes go through Alembic revisions in ``migrations/``.
"""
