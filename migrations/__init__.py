"""Alembic environment and revisions of the RTHO database (shipped inside the package)."""
