"""Domain errors of the service; the servicer maps each to its gRPC status code."""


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
