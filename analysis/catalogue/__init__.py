"""The run catalogue and per-valve history (SQLite by default, PostgreSQL for a lab):
runs, knocks, features, events, calibrations across every run; drift and wear charts.

Public surface:
    Catalogue, CatalogueError, RunInfo   the store (store.py)
    catalogue_serial                     a simulated or replayed valve's own name space
    default_url, data_dir                where it lives (PRVBENCH_CATALOGUE, XDG_DATA_HOME)
    drift, DriftSignal                   control charts per valve (drift.py)
"""

from analysis.catalogue.store import (
    Catalogue,
    CatalogueError,
    RunInfo,
    catalogue_serial,
    data_dir,
    default_url,
    file_hash,
    new_run_uid,
)

__all__ = ["Catalogue", "CatalogueError", "RunInfo", "catalogue_serial", "data_dir",
           "default_url", "file_hash", "new_run_uid"]
