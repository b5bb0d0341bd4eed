"""The catalogue's tables, one SQLAlchemy Core schema for SQLite and PostgreSQL.

runs       one `prvbench run` (or one run folder ingested): plan, rig, operator, valve,
           software, start/end, status (running until it ends: a killed run stays
           "running" and is listed as incomplete), verdict and cause
knocks     one recording: its path and content hash (the identity: ingesting twice adds
           nothing), case, repetition, verdict, comparison metrics
features   every feature of analysis per knock: measured, twin, error (long form, so a
           query names features without a schema change), the predictive interlock's
           ``prediction.p2v_max_bar`` and the oil it was fired in
           (``conditions.oil_temp_degc``, measured; kept for a knock with a problem too)
events     interlocks, faults, aborts of a run or knock
valves     serial and type of each valve under test
calibrations  fitted parameters with intervals (`prvbench calibrate --catalogue`)
twin_parameters  each parameter set used, by content hash
"""

from __future__ import annotations

from sqlalchemy import (
    JSON,
    Boolean,
    Column,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Table,
    Text,
)

SCHEMA_VERSION = 1        # bump with every migration; Alembic revision "000<N>"

metadata = MetaData()

meta = Table("prvbench_meta", metadata,
             Column("key", String(64), primary_key=True),
             Column("value", Text, nullable=False))

valves = Table("valves", metadata,
               Column("serial", String(64), primary_key=True),
               Column("valve_type", String(128), nullable=False),
               Column("first_seen", Float, nullable=False))

twin_parameters = Table("twin_parameters", metadata,
                        Column("hash", String(32), primary_key=True),
                        Column("origin", Text, nullable=False),
                        Column("content", JSON, nullable=False))

runs = Table("runs", metadata,
             Column("id", Integer, primary_key=True, autoincrement=True),
             Column("run_uid", String(64), nullable=False, unique=True),
             Column("plan", String(128)),
             Column("rig", String(256)),
             Column("operator", String(128)),
             Column("valve_serial", String(64), ForeignKey("valves.serial"), index=True),
             Column("software_version", String(64)),
             Column("started", Float, index=True),
             Column("ended", Float),
             Column("status", String(16), nullable=False),     # running | complete
             Column("verdict", String(16)),
             Column("cause", Text),
             Column("knocks_done", Integer),
             Column("knocks_planned", Integer),
             Column("out_dir", Text),
             Column("twin_parameters_hash", String(32),
                    ForeignKey("twin_parameters.hash")))

knocks = Table("knocks", metadata,
               Column("id", Integer, primary_key=True, autoincrement=True),
               Column("run_id", Integer, ForeignKey("runs.id"), nullable=False, index=True),
               Column("recording_path", Text, nullable=False),
               Column("recording_hash", String(64), nullable=False, unique=True),
               Column("valve_serial", String(64), index=True),
               Column("case_id", String(64), nullable=False),
               Column("repetition", Integer, nullable=False),
               Column("started", Float),
               Column("verdict", String(16), nullable=False),
               Column("cause", Text),
               Column("metrics", JSON))
Index("ix_knocks_valve_case", knocks.c.valve_serial, knocks.c.case_id, knocks.c.started)

features = Table("features", metadata,
                 Column("knock_id", Integer, ForeignKey("knocks.id"), primary_key=True),
                 Column("name", String(64), primary_key=True),
                 Column("measured", Float),
                 Column("twin", Float),
                 Column("error", Float))

events = Table("events", metadata,
               Column("id", Integer, primary_key=True, autoincrement=True),
               Column("run_id", Integer, ForeignKey("runs.id"), nullable=False, index=True),
               Column("knock_id", Integer, ForeignKey("knocks.id")),
               Column("kind", String(64), nullable=False),
               Column("t_s", Float),
               Column("message", Text))

calibrations = Table("calibrations", metadata,
                     Column("id", Integer, primary_key=True, autoincrement=True),
                     Column("valve_serial", String(64), index=True),
                     Column("created", Float, nullable=False),
                     Column("recordings", JSON, nullable=False),
                     Column("parameter", String(64), nullable=False),
                     Column("value", Float, nullable=False),
                     Column("ci95", Float),
                     Column("unit", String(16)),
                     Column("explained", Boolean))

__all__ = ["SCHEMA_VERSION", "calibrations", "events", "features", "knocks", "meta",
           "metadata", "runs", "twin_parameters", "valves"]
