"""Formats in and out: scans, fits, pose sequences, meshes; validation with clear errors."""
