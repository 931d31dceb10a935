"""The two modes of the correspondence search in training, behind one interface.

``recompute``: every :meth:`~CorrespondenceProvider.get` runs the search (the reference's way, the
clear baseline). ``cached``: :meth:`~CorrespondenceProvider.prepare` searches once for a whole
sample set and stores the result with the samples; ``get`` only slices it.

This module sits above both :mod:`fite_core.template.correspondence` (the search) and
:mod:`fite_core.template.sampling` (the samples, which carry cached correspondences), so neither of
those two imports the other's types back.

Dimension legend: B batch (scans), J joints, S scans of a sample set.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from jaxtyping import Float
from torch import Tensor

from fite_core.errors import InvalidInputError, ShapeError
from fite_core.template.config import MODE_CACHED, MODE_RECOMPUTE
from fite_core.template.correspondence import Correspondences, CorrespondenceSearch
from fite_core.template.sampling import TrainingSamples


class CorrespondenceProvider(ABC):
    """Correspondences of training batches; ``recompute`` and ``cached`` behind one interface.

    Args:
        search: the configured search.
        scan_transforms: canonical-to-posed transforms of every scan (indexed by ``scan_index``).
    """

    mode: str

    def __init__(self, search: CorrespondenceSearch, scan_transforms: Float[Tensor, "S J 4 4"]) -> None:
        if scan_transforms.ndim != 4 or scan_transforms.shape[2:] != (4, 4):
            raise ShapeError(f"scan_transforms have shape {tuple(scan_transforms.shape)}", accepted="S x J x 4 x 4")
        self.search = search
        self.scan_transforms = scan_transforms

    def transforms_of(self, samples: TrainingSamples) -> Float[Tensor, "B J 4 4"]:
        index = samples.scan_index.to(self.scan_transforms.device)
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= self.scan_transforms.shape[0]):
            raise InvalidInputError(
                f"scan indices {index.tolist()}", f"indices below {self.scan_transforms.shape[0]} (the known scans)"
            )
        return self.scan_transforms[index].to(samples.points.device)

    @abstractmethod
    def prepare(self, samples: TrainingSamples) -> TrainingSamples:
        """Called once when a new sample set is drawn; returns the samples to batch from."""

    @abstractmethod
    def get(self, batch: TrainingSamples) -> Correspondences:
        """Correspondences of a batch taken from the prepared samples (``samples.select``)."""


class RecomputeCorrespondences(CorrespondenceProvider):
    """Search at every call (the reference's way)."""

    mode = MODE_RECOMPUTE

    def prepare(self, samples: TrainingSamples) -> TrainingSamples:
        return samples

    def get(self, batch: TrainingSamples) -> Correspondences:
        return self.search(batch.points, self.transforms_of(batch))


class CachedCorrespondences(CorrespondenceProvider):
    """Search once per sample set; the result travels with the samples."""

    mode = MODE_CACHED

    def prepare(self, samples: TrainingSamples) -> TrainingSamples:
        return samples.with_correspondences(self.search(samples.points, self.transforms_of(samples)))

    def get(self, batch: TrainingSamples) -> Correspondences:
        if batch.correspondences is None:
            raise InvalidInputError(
                "the batch carries no cached correspondences", "a batch selected from samples returned by prepare()"
            )
        return batch.correspondences


def make_correspondence_provider(
    search: CorrespondenceSearch, scan_transforms: Float[Tensor, "S J 4 4"], mode: str | None = None
) -> CorrespondenceProvider:
    """The provider of ``mode`` (default: ``search.config.mode``)."""
    mode = mode or search.config.mode
    providers: dict[str, type[CorrespondenceProvider]] = {
        MODE_RECOMPUTE: RecomputeCorrespondences,
        MODE_CACHED: CachedCorrespondences,
    }
    if mode not in providers:
        raise InvalidInputError(f"correspondence mode {mode!r}", " | ".join(providers))
    return providers[mode](search, scan_transforms)
