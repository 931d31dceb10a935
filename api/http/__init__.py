"""The web layer: the app factory, one router per resource, schemas per use, the tenant look-ups
(deps), the one problem+json error handler, request limits, ranges, pagination, uploads, trusted
hosts, metrics, the OpenAPI dump and the viewer. The worker imports nothing from here."""
