"""The perception cache: every perception output of every viewpoint, computed once.

For each viewpoint and its 36 views: captions, open-vocabulary detections over a growing
vocabulary, floor and door-frame masks (RLE), FREE clearance per (viewpoint, neighbour),
per-view feature vectors, view images (encoded PNG/JPEG, ``images``; opt-in at lookup) and,
when asked for, per-object features (``objects``) and an LLM's one-sentence summary of each
heading column's captions (``summaries``: NavGPT's observation summariser), in Parquet
shards hive-partitioned by backend, kind and scan, with a DuckDB catalogue of their
provenance (``store``). ``precompute`` fills it resumably from a backend (``sim``, ``hf``, or ``duet-hdf5``: VLN-DUET's released
feature files imported, ``backends``); ``PerceptionCache`` serves one viewpoint's observation to the replay loop
(``lookup``), with the viewpoint's object proposals, which ``proposals.match`` gives each
detection's box its object by; ``free`` is the paper's FREE raycasting; ``images`` renders or projects the views.
"""

from cache.perception.backends import (
    PerceptionBackend,
    ViewpointOutput,
    backend_names,
    make_backend,
    register_backend,
)
from cache.perception.errors import (
    BackendError,
    CacheMissError,
    CatalogError,
    CorruptShardError,
    ImageSizeError,
    ModelLoadError,
    PerceptionError,
    PrecomputeLockedError,
    UnavailableError,
)
from cache.perception.free import FreeConfig, free_rays
from cache.perception.info import CacheInfo, cache_info, format_info
from cache.perception.lookup import PerceptionCache
from cache.perception.precompute import PrecomputeConfig, PrecomputeReport, precompute
from cache.perception.proposals import Proposal, ProposalIndex, match, match_id
from cache.perception.store import Catalog, ShardRecord, perception_dir, sql_views
from cache.perception.types import (
    ALL_KINDS,
    CAPTIONS,
    DETECTIONS,
    EVERY_KIND,
    FEATURES,
    FREE,
    IMAGES,
    KINDS,
    MASKS,
    OBJECTS,
    SUMMARIES,
    Deferred,
    Detection,
    FreeRay,
    ObjectFeatures,
    ViewImage,
    ViewImages,
    ViewMasks,
    ViewpointPerception,
)
from cache.perception.vocab import canonical_label, world_vocabulary

__all__ = [
    "ALL_KINDS", "CAPTIONS", "DETECTIONS", "EVERY_KIND", "FEATURES", "FREE", "IMAGES", "KINDS",
    "MASKS", "OBJECTS", "SUMMARIES", "BackendError", "CacheInfo", "CacheMissError", "Catalog",
    "CatalogError",
    "CorruptShardError", "Deferred", "Detection", "FreeConfig", "FreeRay", "ImageSizeError",
    "ModelLoadError", "ObjectFeatures", "PerceptionBackend", "PerceptionCache", "PerceptionError",
    "PrecomputeConfig", "PrecomputeLockedError", "PrecomputeReport", "Proposal", "ProposalIndex",
    "ShardRecord", "UnavailableError", "ViewImage", "ViewImages", "ViewMasks", "ViewpointOutput",
    "ViewpointPerception", "backend_names", "cache_info", "canonical_label", "format_info",
    "free_rays", "make_backend", "match", "match_id", "perception_dir", "precompute",
    "register_backend",
    "sql_views", "world_vocabulary",
]
