"""Key expressions of the evaluation bus, built here and nowhere else.

Every key lives under ``[<namespace>/]crystalbox/``; a namespace lets several
deployments share one router without seeing each other's workers.

``crystalbox/eval/<worker>``
    The queryable of one worker process: evaluation requests go here. Zenoh does not
    load-balance a shared queryable, so each worker has its own and the dispatcher picks.
``crystalbox/workers/<worker>``
    The liveliness token of one worker process (declared after its queryable).
``crystalbox/problem/<hash>``
    The queryable, declared by whoever dispatches, that serves a problem by its content hash.
``crystalbox/front``
    Where final fronts are pushed (a :class:`~crystalbox.io.protocol.FrontPublication` as a
    query payload); each receiver (the analysis service) serves it and answers with a receipt.

Worker ids and bus identities: on a router with access control every authenticated worker
*identity* (its user name, or its certificate's common name) owns the worker ids
``<identity>`` and ``<identity>.<anything>`` and may serve those ids' keys only
(:func:`owned_worker_ids`, :func:`worker_id_of`); ``.`` is the separator, so an identity
has none.
"""

from __future__ import annotations

import re

from ..errors import ProtocolError

_SEGMENT = re.compile(r"^[A-Za-z0-9_.-]{1,128}$")
_HASH = re.compile(r"^[0-9a-f]{64}$")
_IDENTITY = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

#: Between a worker identity and the rest of a worker id: ``node7.host-1234-a1b2c3``.
IDENTITY_SEPARATOR = "."


def _check(value: str, what: str) -> str:
    if not isinstance(value, str) or not _SEGMENT.fullmatch(value):
        raise ProtocolError(f"{what} must be 1-128 characters from [A-Za-z0-9_.-], got {value!r:.80}")
    return value


def is_run_id(value: object) -> bool:
    """Whether ``value`` is a run id: one key segment, 1-128 characters from [A-Za-z0-9_.-]."""
    return isinstance(value, str) and _SEGMENT.fullmatch(value) is not None


def check_namespace(namespace: str) -> str:
    """A namespace: empty, or '/'-separated segments of [A-Za-z0-9_.-].

    Raises
    ------
    ProtocolError
        If it contains wildcards, empty segments or other characters.
    """
    if namespace == "":
        return namespace
    for segment in namespace.split("/"):
        _check(segment, "a namespace segment")
    return namespace


def check_worker_id(worker: str) -> str:
    """A worker id: one key segment of [A-Za-z0-9_.-]."""
    return _check(worker, "a worker id")


def check_worker_identity(identity: str) -> str:
    """A worker identity (a user name or certificate name that owns worker ids): 1-64 of [A-Za-z0-9_-].

    No ``.``: it separates the identity from the rest of an id, so that no identity's ids
    are another's (``node7`` and ``node7.a`` would both own ``node7.a.x``).
    """
    if not isinstance(identity, str) or not _IDENTITY.fullmatch(identity):
        raise ProtocolError(f"a worker identity must be 1-64 characters from [A-Za-z0-9_-] (no '.'), "
                            f"got {identity!r:.80}")
    return identity


def worker_id_of(identity: str, local_id: str) -> str:
    """The worker id ``<identity>.<local_id>``: one of the ids ``identity`` owns."""
    return check_worker_id(f"{check_worker_identity(identity)}{IDENTITY_SEPARATOR}{local_id}")


def is_owned_by(worker: str, identity: str) -> bool:
    """True if ``identity`` owns worker id ``worker`` (it is ``<identity>`` or ``<identity>.…``)."""
    return worker == identity or worker.startswith(identity + IDENTITY_SEPARATOR)


def owned_worker_ids(identity: str) -> tuple[str, str]:
    """The worker ids ``identity`` owns, as key-expression chunks: ``<identity>``, ``<identity>.$*``.

    ``$*`` matches any characters within one chunk, so the second stands for every
    ``<identity>.<anything>`` and for nothing of another identity.
    """
    check_worker_identity(identity)
    return identity, f"{identity}{IDENTITY_SEPARATOR}$*"


def check_problem_hash(problem_hash: str) -> str:
    """A problem hash: 64 lower-case hex digits (sha256)."""
    if not isinstance(problem_hash, str) or not _HASH.fullmatch(problem_hash):
        raise ProtocolError(f"a problem hash must be 64 lower-case hex digits, got {problem_hash!r:.80}")
    return problem_hash


def _root(namespace: str) -> str:
    check_namespace(namespace)
    return f"{namespace}/crystalbox" if namespace else "crystalbox"


def eval_key(worker: str, namespace: str = "") -> str:
    """Where worker ``worker`` takes evaluation requests."""
    return f"{_root(namespace)}/eval/{check_worker_id(worker)}"


def worker_token_key(worker: str, namespace: str = "") -> str:
    """The liveliness token of worker ``worker``."""
    return f"{_root(namespace)}/workers/{check_worker_id(worker)}"


def workers_selector(namespace: str = "") -> str:
    """Matches the liveliness token of every worker in the namespace."""
    return f"{_root(namespace)}/workers/*"


def worker_from_token_key(key: str, namespace: str = "") -> str:
    """The worker id in a liveliness key from :func:`worker_token_key`.

    Raises
    ------
    ProtocolError
        If ``key`` is not a worker token key of this namespace.
    """
    prefix = f"{_root(namespace)}/workers/"
    if not key.startswith(prefix):
        raise ProtocolError(f"{key!r:.120} is not a worker token key under {prefix!r}")
    return check_worker_id(key[len(prefix):])


def problem_key(problem_hash: str, namespace: str = "") -> str:
    """Where the problem with content hash ``problem_hash`` is served."""
    return f"{_root(namespace)}/problem/{check_problem_hash(problem_hash)}"


def front_key(namespace: str = "") -> str:
    """Where final fronts are published (queried with the publication as payload)."""
    return f"{_root(namespace)}/front"
