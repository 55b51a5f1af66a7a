"""Prefect tasks, one module per pipeline stage; conventions in flows/__init__.py."""
