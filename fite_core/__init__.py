"""FITE core: the science of the avatar service as a plain library.

No web, queue or settings imports live here; every long computation takes a
:class:`fite_core.progress.Progress` for progress reports and cooperative cancellation.
"""

__version__ = "0.1.0"
