"""Inputs built for the tests and the benchmarks alike: analytic bodies, meshes, stand-in templates, ports.

``tests/`` and ``bench/`` both import from here, and ``bench/`` never imports ``tests/`` (a benchmark
then runs without the test suite's modules, and a test helper's change cannot silently change a
benchmark). Nothing here imports pytest, ``tests/`` or ``bench/``; only fite_core and libraries.
Not part of the installed packages (``pyproject.toml`` ships fite_core, api and worker).
"""
