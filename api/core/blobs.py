"""Reference counts of the content-addressed files (the ``blobs`` table): scans, referred to by scan
rows, and uploaded pose sequences, referred to by animation rows; kept in the same transaction as
the rows that refer to them.

The same scan content uploaded by two tenants is one file in the store (``scans/ab/<sha256>.npz``)
and two rows. Counting the rows at delete time is racy: an upload writes the file, then commits
its row; a delete of the other tenant's row in between counted no other row and deleted the file
under the upload. Here instead:

- an upload takes its references (:func:`hold_blobs`: ``refs + n``, which locks the key's row on
  PostgreSQL and the database's write lock on SQLite) *before* it writes the file, and commits them
  with its rows;
- a delete lowers the count in the transaction that deletes the row (:func:`drop_blob`), and
  :func:`commit_and_release` commits, then, in a transaction of its own per key, deletes the count's
  row only where it is still 0 (that statement waits for an upload holding the key) and the file
  with it, before that commit, so an upload that comes next writes the file again.

A process killed between the commit and the release leaves a count of 0 and the file: the file is
kept (never lost); the next delete or upload of that content takes it up again.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable

from sqlalchemy import delete, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from api.core.db.models import Blob
from api.core.services import Services

log = logging.getLogger(__name__)

PENDING = "fite_unreferenced_blobs"  # Session.info: keys whose count a delete lowered


def scan_key(digest: str) -> str:
    """The store key of a normalised scan npz of sha256 ``digest`` (content-addressed, shared by tenants)."""
    return f"scans/{digest[:2]}/{digest}.npz"


def hold_blobs(session: Session, keys: Iterable[str]) -> None:
    """One reference more per occurrence of each key, in the session's transaction (which holds the
    keys' rows locked until it ends): call it before the files are written."""
    counts = Counter(keys)
    if not counts:
        return
    dialect = session.get_bind().dialect.name
    insert = postgresql.insert if dialect == "postgresql" else sqlite.insert
    for key, n in sorted(counts.items()):  # one order in every process: no deadlock between two uploads
        stmt = insert(Blob).values(key=key, refs=n)
        session.execute(stmt.on_conflict_do_update(index_elements=[Blob.key], set_={"refs": Blob.refs + n}))


def drop_blob(session: Session, key: str) -> None:
    """One reference less to ``key`` in the session's transaction; the file goes at
    :func:`commit_and_release` when no reference is left."""
    session.execute(update(Blob).where(Blob.key == key).values(refs=Blob.refs - 1))
    session.info.setdefault(PENDING, set()).add(key)


def commit_and_release(services: Services, session: Session) -> None:
    """Commit the session, then delete the files its deletes left unreferenced."""
    keys = sorted(session.info.pop(PENDING, set()))
    session.commit()
    release_unreferenced(services, keys)


def release_unreferenced(services: Services, keys: Iterable[str]) -> list[str]:
    """Delete the files of ``keys`` whose count is 0 (each in a transaction of its own, the file
    deleted before its commit); the keys deleted. A store error keeps the count's row (logged)."""
    gone = []
    for key in keys:
        try:
            with services.db.transaction() as s:
                if s.execute(delete(Blob).where(Blob.key == key, Blob.refs <= 0)).rowcount:
                    services.store.delete(key)
                    gone.append(key)
        except Exception as err:  # the store or the database: the file stays, its count row at 0
            log.warning("could not delete the unreferenced file %s (%s); it is kept", key, type(err).__name__)
    return gone
