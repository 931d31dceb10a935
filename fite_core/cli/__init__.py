"""The ``fite`` command line: thin typed wrappers around the library (printing is allowed here)."""
