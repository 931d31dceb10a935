"""The FITE web service, in rooms: ``api.core`` (what the API and the worker share, free of HTTP:
settings, database, artefact storage, queue, tenants, webhooks, bodies, the job's view and the
service's errors), ``api.http`` (the web layer: the FastAPI app, routes, schemas, the tenant
look-ups, the one problem+json handler) and the entry points ``serve``, ``cli`` and ``client``.

Importing this package imports nothing heavy: torch is only imported by the few request paths
that validate scans against a body, and then lazily.
"""
