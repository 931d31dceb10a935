"""Metadata storage: SQLAlchemy 2 models, sessions, Alembic migrations."""

from api.core.db.models import Animation, Artefact, Avatar, Base, Job, JobKind, JobState, Outfit, Scan, Subject
from api.core.db.session import Database

__all__ = [
    "Animation",
    "Artefact",
    "Avatar",
    "Base",
    "Database",
    "Job",
    "JobKind",
    "JobState",
    "Outfit",
    "Scan",
    "Subject",
]
