"""Where artifacts live: a local folder (default) or s3:// store of atomic Parquet files,
committed by manifest, plus the quarantine and the model registry kept in the same store.
"""

from roverpipeline.storage.errors import ArtifactNotFoundError, IntegrityError
from roverpipeline.storage.layout import IMAGE_PARTITIONS
from roverpipeline.storage.quarantine import append_quarantine, read_quarantine
from roverpipeline.storage.registry import ModelRegistry
from roverpipeline.storage.store import ArtifactStore
from roverpipeline.storage.uri import open_store
from roverpipeline.storage.writer import ArtifactWriter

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
