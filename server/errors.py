"""Domain errors of the labelling service.

Service code (assignment, registration, jobs, auth) raises these; exactly one place,
:mod:`server.api.errors`, turns them into HTTP responses. Each error carries a message meant
for the caller: it names the offending value and what was expected.
"""

from __future__ import annotations


class DomainError(Exception):
    """Base class. ``code`` is a stable machine-readable name sent alongside the message."""

    code = "error"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class NotFound(DomainError):
    """The named object (query, segment, run, rater) does not exist."""

    code = "not_found"


class Conflict(DomainError):
    """The request contradicts the stored state (closed query, different second label...)."""

    code = "conflict"


class InvalidInput(DomainError):
    """The request is well-formed but its values are not acceptable."""

    code = "invalid_input"


class BadRequest(DomainError):
    """The request body cannot be read as JSON (not UTF-8, not JSON, numbers too large...)."""

    code = "bad_request"


class UnsupportedMediaType(DomainError):
    """The request body is not sent as JSON (missing or other Content-Type)."""

    code = "unsupported_media_type"


class Unauthenticated(DomainError):
    """No token, an unknown token, or the token of a disabled rater."""

    code = "unauthenticated"


class Forbidden(DomainError):
    """The caller is known but their role does not allow this action."""

    code = "forbidden"


class SchemaNotReady(DomainError):
    """The database exists but its schema is not at the revision this code expects."""

    code = "schema_not_ready"


class Unavailable(DomainError):
    """A dependency of the request (e.g. the segment store) cannot serve it right now."""

    code = "unavailable"
