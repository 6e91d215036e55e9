"""The Parquet encoding of every session table (:mod:`tracelab.session.tables`, whole or
streamed): page checksums (readers verify them), a dictionary for all but the
floating-point columns, min / max statistics of all but the string columns."""

from __future__ import annotations

import pyarrow as pa

__all__ = ["dictionary_columns", "statistics_columns", "parquet_options"]


def dictionary_columns(schema: pa.Schema) -> list[str]:
    """The columns Parquet dictionary-encodes: all but the floating-point ones (their values
    rarely repeat; trying a dictionary on them and falling back cost a third of the writing
    time of the trajectories table, and the files come out smaller without)."""
    return [f.name for f in schema if not pa.types.is_floating(f.type)]


def statistics_columns(schema: pa.Schema) -> list[str]:
    """The columns Parquet writes min / max statistics of: all but the string ones (track ids,
    sources, names: tracelab reads whole files and never prunes by them; their statistics
    cost a sixth of the writing time of the large tables)."""
    return [f.name for f in schema if not (pa.types.is_string(f.type) or pa.types.is_large_string(f.type))]


def parquet_options(schema: pa.Schema) -> dict:
    """The Parquet writer options of every session table (whole or streamed)."""
    return {"write_page_checksum": True, "use_dictionary": dictionary_columns(schema),
            "write_statistics": statistics_columns(schema)}
