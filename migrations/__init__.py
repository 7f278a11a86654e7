"""Alembic environment of the policy library (driven by :mod:`library_store.migrate`)."""
