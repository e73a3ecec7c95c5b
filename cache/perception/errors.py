"""Errors of the perception cache. Each message names the scan, viewpoint, file or model it is
about and, where one exists, the command that fixes it."""

from __future__ import annotations

from harness.core.errors import CacheMiss, HarnessError


class PerceptionError(HarnessError):
    """Base class of every error the perception cache raises on purpose."""


class CacheMissError(PerceptionError, CacheMiss):
    """A lookup asked for something the cache does not hold (scan, viewpoint, kind or label)."""

    def __init__(self, message: str, *, scan: str, viewpoint: str | None = None,
                 missing: str = "", command: str = "") -> None:
        self.reason = message
        self.scan = scan
        self.viewpoint = viewpoint
        self.missing = missing
        self.command = command
        where = f"scan {scan}" + (f", viewpoint {viewpoint}" if viewpoint else "")
        fix = f"; fill it with: {command}" if command else ""
        super().__init__(f"{where}: {message}{fix}")


class UnavailableError(CacheMissError):
    """The kind cannot exist for this scan with this backend (e.g. FREE on real REVERIE data,
    which ships no depth or masks); recorded as such in the catalogue, never invented."""


class CorruptShardError(PerceptionError, CacheMiss):
    """A shard file is missing, truncated, unreadable, or disagrees with the catalogue
    (content hash, row count, schema). It is never used; precompute recomputes it. Like a
    miss it stops a replay (every episode in the scan would meet it): a setup problem, never
    an agent's failure."""


class CatalogError(PerceptionError):
    """The catalogue itself is unreadable, locked or of an unknown format version."""


class ModelLoadError(PerceptionError):
    """A model path does not exist or a model id cannot be loaded (offline, no local copy)."""


class ImageSizeError(PerceptionError):
    """An image or mask has a size other than the one the backend/cache was configured for."""


class BackendError(PerceptionError):
    """Unknown backend name, bad backend option, or a backend that cannot run on this world."""


class PrecomputeLockedError(PerceptionError):
    """Another precompute holds this cache's lock."""
