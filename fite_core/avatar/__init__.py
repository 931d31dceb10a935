"""Stage two of FITE: point avatars with projection-based pose encoding (see issue 5)."""
