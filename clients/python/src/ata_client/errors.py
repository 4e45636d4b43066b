"""Python exceptions for gRPC status codes.

Every error the controller client raises for a failed call is an :class:`AtaError` carrying the
gRPC status code (``err.code``, a :class:`grpc.StatusCode`) and the server's message
(``err.message``; the middleware's messages start with the offending field's path, e.g.
``observation.cameras[0].image.data: expected 150528 bytes ...``).  One subclass per code, so

    try:
        ep.act(images, instruction)
    except InvalidArgumentError as e:      # also a ValueError
        ...
    except UnavailableError:               # also a ConnectionError; safe to retry
        ...
    except DeadlineExceededError:          # also a TimeoutError
        ...

A policy backend built with :mod:`ata_client.backend` raises the same classes to answer with a
given code (``raise InvalidArgumentError("observation.cameras[0]: wrong size")``).
"""

from __future__ import annotations

import grpc

__all__ = [
    "AbortedError",
    "AlreadyExistsError",
    "AtaError",
    "CancelledError",
    "DataLossError",
    "DeadlineExceededError",
    "FailedPreconditionError",
    "InternalError",
    "InvalidArgumentError",
    "NotFoundError",
    "OutOfRangeError",
    "PermissionDeniedError",
    "ResourceExhaustedError",
    "UnauthenticatedError",
    "UnavailableError",
    "UnimplementedError",
    "UnknownError",
    "error_for_code",
    "from_rpc_error",
    "status_code",
]


class AtaError(Exception):
    """A failed call: a gRPC status code and its message.

    ``AtaError(code, message)``; the subclasses take only the message.  ``str(err)`` is
    ``"INVALID_ARGUMENT: observation...: ..."``.
    """

    #: The subclass's status code (``UNKNOWN`` for the base class).
    CODE: grpc.StatusCode = grpc.StatusCode.UNKNOWN

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(message)
        self.code: grpc.StatusCode = code
        self.message: str = message

    @property
    def code_value(self) -> int:
        """The numeric status code (3 = INVALID_ARGUMENT, 14 = UNAVAILABLE, ...)."""
        return int(self.code.value[0])

    @property
    def retryable(self) -> bool:
        """Whether repeating the same call may succeed (UNAVAILABLE: the backend or server is down or
        shutting down).  RESOURCE_EXHAUSTED may clear later too, but only after another episode ends."""
        return self.code == grpc.StatusCode.UNAVAILABLE

    def __str__(self) -> str:
        return f"{self.code.name}: {self.message}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.message!r})"

    def __reduce__(self) -> tuple[object, ...]:  # keep copy/deepcopy working with the 1-arg subclasses
        if type(self) is AtaError:
            return (AtaError, (self.code, self.message))
        return (type(self), (self.message,))


class _CodedError(AtaError):
    """Base of the one-code subclasses: constructed from the message alone."""

    def __init__(self, message: str) -> None:
        super().__init__(type(self).CODE, message)


class CancelledError(_CodedError):
    """CANCELLED: the call was cancelled (usually by the caller)."""

    CODE = grpc.StatusCode.CANCELLED


class UnknownError(_CodedError):
    """UNKNOWN."""

    CODE = grpc.StatusCode.UNKNOWN


class InvalidArgumentError(_CodedError, ValueError):
    """INVALID_ARGUMENT: a malformed request; the message names the field and the limit it broke."""

    CODE = grpc.StatusCode.INVALID_ARGUMENT


class DeadlineExceededError(_CodedError, TimeoutError):
    """DEADLINE_EXCEEDED: the call (or the backend, or a fail-closed attention probe) ran out of time."""

    CODE = grpc.StatusCode.DEADLINE_EXCEEDED


class NotFoundError(_CodedError, LookupError):
    """NOT_FOUND: unknown or expired episode id."""

    CODE = grpc.StatusCode.NOT_FOUND


class AlreadyExistsError(_CodedError):
    """ALREADY_EXISTS."""

    CODE = grpc.StatusCode.ALREADY_EXISTS


class PermissionDeniedError(_CodedError):
    """PERMISSION_DENIED."""

    CODE = grpc.StatusCode.PERMISSION_DENIED


class ResourceExhaustedError(_CodedError):
    """RESOURCE_EXHAUSTED: too many open episodes (or a message over the size limit)."""

    CODE = grpc.StatusCode.RESOURCE_EXHAUSTED


class FailedPreconditionError(_CodedError):
    """FAILED_PRECONDITION: e.g. fail-closed attention guidance with a backend without attention, or a
    configured guidance that does not fit the backend."""

    CODE = grpc.StatusCode.FAILED_PRECONDITION


class AbortedError(_CodedError):
    """ABORTED."""

    CODE = grpc.StatusCode.ABORTED


class OutOfRangeError(_CodedError):
    """OUT_OF_RANGE."""

    CODE = grpc.StatusCode.OUT_OF_RANGE


class UnimplementedError(_CodedError, NotImplementedError):
    """UNIMPLEMENTED: e.g. a backend without the attention probe."""

    CODE = grpc.StatusCode.UNIMPLEMENTED


class InternalError(_CodedError):
    """INTERNAL: the backend answered something malformed, or a bug."""

    CODE = grpc.StatusCode.INTERNAL


class UnavailableError(_CodedError, ConnectionError):
    """UNAVAILABLE: the server or its backend cannot be reached, or the server is shutting down. Safe to retry."""

    CODE = grpc.StatusCode.UNAVAILABLE


class DataLossError(_CodedError):
    """DATA_LOSS."""

    CODE = grpc.StatusCode.DATA_LOSS


class UnauthenticatedError(_CodedError):
    """UNAUTHENTICATED."""

    CODE = grpc.StatusCode.UNAUTHENTICATED


_BY_CODE: dict[grpc.StatusCode, type[_CodedError]] = {
    cls.CODE: cls
    for cls in (
        CancelledError,
        UnknownError,
        InvalidArgumentError,
        DeadlineExceededError,
        NotFoundError,
        AlreadyExistsError,
        PermissionDeniedError,
        ResourceExhaustedError,
        FailedPreconditionError,
        AbortedError,
        OutOfRangeError,
        UnimplementedError,
        InternalError,
        UnavailableError,
        DataLossError,
        UnauthenticatedError,
    )
}
_BY_VALUE: dict[int, grpc.StatusCode] = {int(c.value[0]): c for c in grpc.StatusCode}


def status_code(code: grpc.StatusCode | int) -> grpc.StatusCode:
    """The :class:`grpc.StatusCode` for a code or its number (unknown numbers give ``UNKNOWN``)."""
    if isinstance(code, grpc.StatusCode):
        return code
    return _BY_VALUE.get(int(code), grpc.StatusCode.UNKNOWN)


def error_for_code(code: grpc.StatusCode | int, message: str) -> AtaError:
    """The :class:`AtaError` subclass instance for ``code`` (a StatusCode or its number, as in
    ``StepError.code``).  ``OK`` is not an error and gives :class:`UnknownError`."""
    c = status_code(code)
    cls = _BY_CODE.get(c)
    if cls is None:
        return UnknownError(f"{message} (status {c.name})" if c != grpc.StatusCode.UNKNOWN else message)
    return cls(message)


def from_rpc_error(error: grpc.RpcError) -> AtaError:
    """Map a :class:`grpc.RpcError` (as raised by a stub call) to an :class:`AtaError`."""
    code_fn = getattr(error, "code", None)
    details_fn = getattr(error, "details", None)
    code = code_fn() if callable(code_fn) else None
    details = details_fn() if callable(details_fn) else None
    if not isinstance(code, grpc.StatusCode):
        code = grpc.StatusCode.UNKNOWN
    return error_for_code(code, details if details is not None else str(error))
