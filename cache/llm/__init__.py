"""The project's single LLM/VLM layer: request types, cache key, backends, disk cache, prices.

Every model call goes ``LLMRequest`` -> ``CachedLLM.complete`` -> ``LLMResult(response, event)``;
agents record the ``LLMEvent`` of each call and sum a ``Usage`` per episode and run.
"""

from cache.llm.backends import (
    API_KEY_ENV,
    API_KEY_FALLBACK_ENV,
    BASE_URL_ENV,
    MODEL_ENV,
    HFBackend,
    LLMBackend,
    OpenAIBackend,
    backend,
    backend_names,
    create_backend,
)
from cache.llm.cache import (
    CACHE_MODES,
    CachedLLM,
    CacheMode,
    CacheStats,
    ImportStats,
    LLMResult,
    cache_stats,
    clear_cache,
    default_cache_dir,
    export_cache,
    import_cache,
    open_llm,
)
from cache.llm.errors import (
    CacheImportError,
    CacheMissError,
    LLMBackendError,
    LLMCallError,
    LLMError,
    LLMRefusalError,
    UnknownBackendError,
)
from cache.llm.key import canonical_json, key_parts, request_key, request_payload
from cache.llm.pricing import PRICES, ModelPrice, cost_usd, price_of
from cache.llm.types import (
    CacheStatus,
    ImagePart,
    LLMEvent,
    LLMRequest,
    LLMResponse,
    Message,
    Part,
    TextPart,
    Usage,
)

__all__ = [
    "API_KEY_ENV", "API_KEY_FALLBACK_ENV", "BASE_URL_ENV", "MODEL_ENV",
    "CACHE_MODES", "PRICES",
    "CacheImportError", "CacheMissError", "CacheMode", "CacheStats", "CacheStatus", "CachedLLM",
    "HFBackend", "ImagePart", "ImportStats", "LLMBackend", "LLMBackendError", "LLMCallError",
    "LLMError", "LLMEvent", "open_llm", "LLMRefusalError", "LLMRequest", "LLMResponse", "LLMResult",
    "Message", "ModelPrice", "OpenAIBackend", "Part", "TextPart", "UnknownBackendError", "Usage",
    "backend", "backend_names", "cache_stats", "canonical_json", "clear_cache", "cost_usd",
    "create_backend", "default_cache_dir", "export_cache", "import_cache", "key_parts",
    "price_of", "request_key", "request_payload",
]
