"""Typed errors of the library.

Every check of user input raises :class:`InvalidInputError` (or a subclass) whose message
says *what* is wrong and *what is accepted*, so that the CLI and the API can show it as is.
"""

from __future__ import annotations

import errno

NO_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


class FiteError(Exception):
    """Base class of every error raised on purpose by fite_core."""


class InvalidInputError(FiteError, ValueError):
    """User input (a file, an array, a parameter) is not acceptable.

    Attributes:
        problem: what is wrong, e.g. ``"pose has 69 values"``.
        accepted: what would be accepted, e.g. ``"72 axis-angle values (24 joints x 3)"``.
        source: where the input came from (a file name, a field), or ``None``.
    """

    def __init__(self, problem: str, accepted: str | None = None, source: str | None = None) -> None:
        self.problem = problem
        self.accepted = accepted
        self.source = source
        text = f"{source}: {problem}" if source else problem
        if accepted:
            text = f"{text}; accepted: {accepted}"
        super().__init__(text)

    def with_source(self, source: str) -> InvalidInputError:
        """The same error attributed to ``source`` (kept if one is already set)."""
        if self.source:
            return self
        return type(self)(self.problem, self.accepted, source)


class ShapeError(InvalidInputError):
    """An array or tensor has the wrong shape; the message shows the shape received."""


class IncompatibleArtefactError(InvalidInputError):
    """An artefact (skinning field, template, avatar) was made for another body or outfit."""


class ValidatedFileChangedError(InvalidInputError):
    """A file that was validated once (an upload) is not the same any more: its digest differs."""


class ResourceLimitError(InvalidInputError):
    """A requested size would exceed what the machine can do (e.g. memory)."""


class CancelledError(FiteError):
    """A long computation stopped because cancellation was requested."""


def is_disk_full(err: BaseException) -> bool:
    """Whether ``err`` is, or was raised while handling or because of, an :class:`OSError` saying that
    the file system is full (``ENOSPC``) or a quota is spent (``EDQUOT``).

    Libraries wrap the operating system's error: ``torch.save`` to a file object raises a
    ``RuntimeError`` ("unexpected pos ...") with the ``OSError`` as its context, so the chain of
    causes and contexts is searched (each exception once).
    """
    seen: set[int] = set()
    todo: list[BaseException] = [err]
    while todo:
        e = todo.pop()
        if id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in NO_SPACE_ERRNOS:
            return True
        todo.extend(x for x in (e.__cause__, e.__context__) if x is not None)
    return False
