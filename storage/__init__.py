"""Where artifacts live: a local folder (default) or s3:// store of atomic Parquet files,
committed by manifest, plus the quarantine and the model registry kept in the same store.
"""

from storage.errors import ArtifactNotFoundError, IntegrityError
from storage.layout import IMAGE_PARTITIONS
from storage.quarantine import append_quarantine, read_quarantine
from storage.registry import ModelRegistry
from storage.store import ArtifactStore
from storage.uri import open_store
from storage.writer import ArtifactWriter

__all__ = [
    "IMAGE_PARTITIONS",
    "ArtifactNotFoundError",
    "ArtifactStore",
    "ArtifactWriter",
    "IntegrityError",
    "ModelRegistry",
    "append_quarantine",
    "open_store",
    "read_quarantine",
]
