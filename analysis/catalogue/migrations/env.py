"""Alembic environment of the catalogue: migrations run on the connection the catalogue
passes in (``config.attributes["connection"]``), never on a URL from an ini file."""

from alembic import context

from analysis.catalogue.schema import metadata

connection = context.config.attributes["connection"]
context.configure(connection=connection, target_metadata=metadata,
                  render_as_batch=connection.dialect.name == "sqlite")
with context.begin_transaction():
    context.run_migrations()
