"""Celery workers: thin adapters from job rows to fite_core calls (``celery -A worker.main worker``)."""
