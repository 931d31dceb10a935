"""What the API and the worker share, free of HTTP: settings, the database (models, sessions,
migrations), artefact storage, the Celery app and its queues, tenants and keys, webhooks and their
egress rules, bodies, the job reaper, event-stream places, log context, the job's view (what
GET /v1/jobs/{id} and the job's webhook send), the service's errors and the serving process's
garbage-collector policy (heap)."""
