"""Benchmarks: ``python -m bench [NAME ...]`` prints one JSON object per figure."""
