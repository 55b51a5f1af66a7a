"""The data contract of the pipeline: versioned Arrow schemas and the records tasks pass.

Importing this package registers every schema, so any reader knows them all.
"""

from schemas.depth import DEPTH
from schemas.detections import DETECTIONS
from schemas.drop_files import DROP_FILES
from schemas.enhanced import ENHANCED
from schemas.keys import artifact_key, canonical_json
from schemas.manifest import MANIFEST, FileEntry, Manifest
from schemas.model_registry import MODEL_CURRENT, MODEL_REGISTRY, ModelInfo, RegisteredModel
from schemas.objects import MATCH_REJECTIONS, MATCHES, OBJECTS, TRAINING_SET
from schemas.products import PAIRS, PRODUCTS
from schemas.quarantine import QUARANTINE, QuarantineEntry, entries_to_table
from schemas.refs import ArtifactRef
from schemas.site import CHECKS, EXPORTS, POSES, SITE_MODELS, SITE_POINTS, TERRAIN
from schemas.spec import SchemaError, SchemaSpec, SchemaVersionError, get_spec, register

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
