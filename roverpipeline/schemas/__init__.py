"""The data contract of the pipeline: versioned Arrow schemas and the records tasks pass.

Importing this package registers every schema, so any reader knows them all.
"""

from roverpipeline.schemas.depth import DEPTH
from roverpipeline.schemas.detections import DETECTIONS
from roverpipeline.schemas.drop_files import DROP_FILES
from roverpipeline.schemas.enhanced import ENHANCED
from roverpipeline.schemas.keys import artifact_key, canonical_json
from roverpipeline.schemas.manifest import MANIFEST, FileEntry, Manifest
from roverpipeline.schemas.model_registry import (
    MODEL_CURRENT,
    MODEL_REGISTRY,
    ModelInfo,
    RegisteredModel,
)
from roverpipeline.schemas.objects import MATCH_REJECTIONS, MATCHES, OBJECTS, TRAINING_SET
from roverpipeline.schemas.products import PAIRS, PRODUCTS
from roverpipeline.schemas.quarantine import QUARANTINE, QuarantineEntry, entries_to_table
from roverpipeline.schemas.refs import ArtifactRef
from roverpipeline.schemas.site import CHECKS, EXPORTS, POSES, SITE_MODELS, SITE_POINTS, TERRAIN
from roverpipeline.schemas.spec import (
    SchemaError,
    SchemaSpec,
    SchemaVersionError,
    get_spec,
    register,
)

__all__ = [
    "CHECKS",
    "DEPTH",
    "DETECTIONS",
    "DROP_FILES",
    "ENHANCED",
    "EXPORTS",
    "MANIFEST",
    "MATCHES",
    "MATCH_REJECTIONS",
    "MODEL_CURRENT",
    "MODEL_REGISTRY",
    "OBJECTS",
    "PAIRS",
    "POSES",
    "PRODUCTS",
    "QUARANTINE",
    "SITE_MODELS",
    "SITE_POINTS",
    "TERRAIN",
    "TRAINING_SET",
    "ArtifactRef",
    "FileEntry",
    "Manifest",
    "ModelInfo",
    "QuarantineEntry",
    "RegisteredModel",
    "SchemaError",
    "SchemaSpec",
    "SchemaVersionError",
    "artifact_key",
    "canonical_json",
    "entries_to_table",
    "get_spec",
    "register",
]
