"""Alembic revisions, named like `0001_initial` so the history reads like a changelog."""
