"""The versioned, crash-safe dataset of gated segments (zarr v3), its recorder and its training sampler."""

from hgdagger.store.dataset import Dataset, RoundInfo
from hgdagger.store.recorder import Recorder
from hgdagger.store.schema import Schema

__all__ = ["Dataset", "Recorder", "RoundInfo", "Schema"]
