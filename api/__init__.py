"""The FITE web service: FastAPI app, settings, database, artefact storage, queue and client.

Importing this package imports nothing heavy: torch is only imported by the few request paths
that validate scans against a body, and then lazily.
"""
