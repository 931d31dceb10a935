"""The errors the service core raises (in the API and in the worker alike), free of HTTP.

Each is a plain exception holding the facts: what was wrong (``detail``), what would be accepted
(``accepted``) and the details a caller may act on (the refused ``field``, when to retry). None
knows a status code: the API's one error handler (api/http/errors.py) maps each kind to its
``application/problem+json`` answer, and the worker records ``str(err)`` as a job's reason.
"""

from __future__ import annotations


class ServiceError(Exception):
    """A refusal of the service core.

    Attributes:
        detail: what was wrong, in words.
        accepted: what would be accepted (``None`` when not applicable).
    """

    def __init__(self, detail: str, accepted: str | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.accepted = accepted


class InvalidRequestError(ServiceError):
    """Input that cannot be used as given (an unknown body, betas that do not fit, a webhook URL
    that may not be called); ``field`` names the refused input when there is one."""

    def __init__(self, detail: str, accepted: str | None = None, *, field: str | None = None) -> None:
        super().__init__(detail, accepted)
        self.field = field


class UnauthorizedError(ServiceError):
    """A missing, malformed, unknown or revoked API key; ``reason`` is the RFC 6750 error code
    (``invalid_token``, ``invalid_request``) when there is one."""

    def __init__(self, detail: str, accepted: str | None = None, *, reason: str | None = None) -> None:
        super().__init__(detail, accepted)
        self.reason = reason


class UnavailableError(ServiceError):
    """A dependency of the service (the broker, the artefact store) cannot be reached; nothing was
    stored, and the same request may be tried again after ``retry_after_s`` seconds."""

    def __init__(self, detail: str, accepted: str | None = None, *, retry_after_s: int = 5) -> None:
        super().__init__(detail, accepted)
        self.retry_after_s = retry_after_s


class BrokerUnavailableError(UnavailableError):
    """The job queue (the Redis broker) cannot be reached."""

    def __init__(self, err: BaseException) -> None:
        super().__init__(
            f"the job queue (Redis broker) is unreachable ({type(err).__name__}); nothing was stored",
            "a retry once the broker is back (GET /readyz says when)",
        )


class StoreUnavailableError(UnavailableError):
    """The artefact store cannot be reached."""

    def __init__(self, store: str, err: BaseException) -> None:
        super().__init__(
            f"the artefact store ({store}) is unreachable ({type(err).__name__}: {err})",
            "a retry once the store is back (GET /readyz says when)",
        )
