"""Small helpers shared by the session log's writer and reader (:mod:`ctm_mcp.server.mcap_log` is the public face)."""

from __future__ import annotations

import datetime as _dt

from mcap.writer import CompressionType

try:
    import zstandard as _zstd  # noqa: F401
except ImportError:
    _zstd = None
try:
    import lz4.frame as _lz4  # noqa: F401
except ImportError:
    _lz4 = None


def package_version() -> str:
    try:
        from ctm_mcp import __version__

        return str(__version__)
    except Exception:  # pragma: no cover
        return "unknown"


def best_compression() -> CompressionType:
    """zstd if ``zstandard`` is installed, else lz4 if ``lz4`` is, else none."""
    if _zstd is not None:
        return CompressionType.ZSTD
    if _lz4 is not None:
        return CompressionType.LZ4
    return CompressionType.NONE


def compression_type(name: str | CompressionType | None) -> CompressionType:
    if isinstance(name, CompressionType):
        return name
    if name in (None, "", "none"):
        return CompressionType.NONE
    if name == "auto":
        return best_compression()
    if name == "zstd":
        return CompressionType.ZSTD if _zstd is not None else best_compression()
    if name == "lz4":
        return CompressionType.LZ4 if _lz4 is not None else best_compression()
    raise ValueError(f"unknown compression {name!r}: use 'auto', 'zstd', 'lz4' or 'none'")


def megabytes(v: float | None) -> int:
    """Megabytes (MiB) -> bytes; None or <= 0: 0 (no cap)."""
    return int(float(v) * 1024 * 1024) if v is not None and float(v) > 0 else 0


def iso_utc(ns: int) -> str:
    """An instant in ns since the epoch as ISO 8601 UTC (``2025-01-31T12:00:00.123456+00:00``)."""
    return _dt.datetime.fromtimestamp(ns / 1e9, tz=_dt.timezone.utc).isoformat()


__all__ = ["best_compression", "compression_type", "package_version", "megabytes", "iso_utc"]
