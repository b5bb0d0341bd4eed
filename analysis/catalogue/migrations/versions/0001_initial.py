"""The catalogue's first schema (SCHEMA_VERSION 1), written out so that later changes to
``analysis.catalogue.schema`` go into later revisions, never into this one.

Revision ID: 0001
Revises:
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table("prvbench_meta",
                    sa.Column("key", sa.String(64), primary_key=True),
                    sa.Column("value", sa.Text, nullable=False))
    op.create_table("valves",
                    sa.Column("serial", sa.String(64), primary_key=True),
                    sa.Column("valve_type", sa.String(128), nullable=False),
                    sa.Column("first_seen", sa.Float, nullable=False))
    op.create_table("twin_parameters",
                    sa.Column("hash", sa.String(32), primary_key=True),
                    sa.Column("origin", sa.Text, nullable=False),
                    sa.Column("content", sa.JSON, nullable=False))
    op.create_table("runs",
                    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
                    sa.Column("run_uid", sa.String(64), nullable=False, unique=True),
                    sa.Column("plan", sa.String(128)),
                    sa.Column("rig", sa.String(256)),
                    sa.Column("operator", sa.String(128)),
                    sa.Column("valve_serial", sa.String(64), sa.ForeignKey("valves.serial")),
                    sa.Column("software_version", sa.String(64)),
                    sa.Column("started", sa.Float),
                    sa.Column("ended", sa.Float),
                    sa.Column("status", sa.String(16), nullable=False),
                    sa.Column("verdict", sa.String(16)),
                    sa.Column("cause", sa.Text),
                    sa.Column("knocks_done", sa.Integer),
                    sa.Column("knocks_planned", sa.Integer),
                    sa.Column("out_dir", sa.Text),
                    sa.Column("twin_parameters_hash", sa.String(32),
                              sa.ForeignKey("twin_parameters.hash")))
    op.create_index("ix_runs_valve_serial", "runs", ["valve_serial"])
    op.create_index("ix_runs_started", "runs", ["started"])
    op.create_table("knocks",
                    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
                    sa.Column("run_id", sa.Integer, sa.ForeignKey("runs.id"), nullable=False),
                    sa.Column("recording_path", sa.Text, nullable=False),
                    sa.Column("recording_hash", sa.String(64), nullable=False, unique=True),
                    sa.Column("valve_serial", sa.String(64)),
                    sa.Column("case_id", sa.String(64), nullable=False),
                    sa.Column("repetition", sa.Integer, nullable=False),
                    sa.Column("started", sa.Float),
                    sa.Column("verdict", sa.String(16), nullable=False),
                    sa.Column("cause", sa.Text),
                    sa.Column("metrics", sa.JSON))
    op.create_index("ix_knocks_run_id", "knocks", ["run_id"])
    op.create_index("ix_knocks_valve_serial", "knocks", ["valve_serial"])
    op.create_index("ix_knocks_valve_case", "knocks", ["valve_serial", "case_id", "started"])
    op.create_table("features",
                    sa.Column("knock_id", sa.Integer, sa.ForeignKey("knocks.id"),
                              primary_key=True),
                    sa.Column("name", sa.String(64), primary_key=True),
                    sa.Column("measured", sa.Float),
                    sa.Column("twin", sa.Float),
                    sa.Column("error", sa.Float))
    op.create_table("events",
                    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
                    sa.Column("run_id", sa.Integer, sa.ForeignKey("runs.id"), nullable=False),
                    sa.Column("knock_id", sa.Integer, sa.ForeignKey("knocks.id")),
                    sa.Column("kind", sa.String(64), nullable=False),
                    sa.Column("t_s", sa.Float),
                    sa.Column("message", sa.Text))
    op.create_index("ix_events_run_id", "events", ["run_id"])
    op.create_table("calibrations",
                    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
                    sa.Column("valve_serial", sa.String(64)),
                    sa.Column("created", sa.Float, nullable=False),
                    sa.Column("recordings", sa.JSON, nullable=False),
                    sa.Column("parameter", sa.String(64), nullable=False),
                    sa.Column("value", sa.Float, nullable=False),
                    sa.Column("ci95", sa.Float),
                    sa.Column("unit", sa.String(16)),
                    sa.Column("explained", sa.Boolean))
    op.create_index("ix_calibrations_valve_serial", "calibrations", ["valve_serial"])
    op.bulk_insert(sa.table("prvbench_meta", sa.column("key"), sa.column("value")),
                   [{"key": "schema_version", "value": "1"}])


def downgrade() -> None:
    for t in ("calibrations", "events", "features", "knocks", "runs", "twin_parameters",
              "valves", "prvbench_meta"):
        op.drop_table(t)
