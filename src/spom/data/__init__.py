"""Episode records and the on-disk dataset layouts (SP-RT-1, SP-HSR)."""

from spom.data.episode import Episode
from spom.data.layout import Dataset, DatasetWriter, read_dataset

__all__ = ["Episode", "Dataset", "DatasetWriter", "read_dataset"]
