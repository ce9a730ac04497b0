"""Domain errors of the service; the servicer maps each to its gRPC status code."""

from pathlib import Path


class ServiceError(Exception):
    """Base: the message names the field or object and the bound it broke."""


class InvalidArgument(ServiceError):
    pass


class NotFound(ServiceError):
    pass


class AlreadyExists(ServiceError):
    pass


class FailedPrecondition(ServiceError):
    pass


class ResourceExhausted(ServiceError):
    pass


class PermissionDenied(ServiceError):
    pass


class Aborted(ServiceError):
    pass


class DeadlineExceeded(ServiceError):
    pass


def redact(text: str, root: Path) -> str:
    """``text`` without the server's data-directory path (it must not reach a client)."""
    for form in sorted({str(Path(root).resolve()), str(Path(root).absolute())}, key=len, reverse=True):
        text = text.replace(form, "DATA")
    return text
