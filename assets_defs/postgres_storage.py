"""Postgres event-log storage whose "latest materialization" of an asset never moves backwards.

dagster-postgres 0.29 stores an event (autocommit insert, which assigns its storage id) and then, in a second
transaction, upserts the asset's row in `asset_keys` with that event as its `last_materialization`. Two runs that
materialize partitions of the same asset at once can interleave: run A inserts event 99, run B inserts event 100
and upserts, then A upserts 99 over it. A downstream step reads that row for the input's provenance, so
`robot_verdict[robot-0]` records robot_object_state's cursor as 99 while its own input is event 100, and Dagster's
stale resolver calls it unsynced forever ("has a new dependency materialization"). The sensor launches up to 12
per-demo runs at once (deploy/dagster.yaml), so this is the normal case, not a corner.

This subclass makes the upsert conditional: a materialization replaces the row's `last_materialization` only if
its storage id is newer. deploy/dagster.yaml names it as the event-log storage.
"""

from collections.abc import Mapping
from typing import Any

import sqlalchemy as db
from dagster._core.storage.event_log.migration import ASSET_KEY_INDEX_COLS
from dagster._core.storage.event_log.schema import AssetKeyTable
from dagster._serdes import ConfigurableClassData
from dagster_postgres import PostgresEventLogStorage
from dagster_postgres.utils import get_token_provider_from_config, pg_url_from_config
from sqlalchemy.dialects import postgresql

# The stored row's storage id, read from its serialized EventLogRecord (JSON text with a "storage_id" field).
_STORED_ID = db.text("(asset_keys.last_materialization::json->>'storage_id')::bigint")


class OrderedPostgresEventLogStorage(PostgresEventLogStorage):
    """PostgresEventLogStorage with a monotonic `asset_keys.last_materialization` (see the module docstring)."""

    @classmethod
    def from_config_value(cls, inst_data: ConfigurableClassData | None,
                          config_value: Mapping[str, Any]) -> "OrderedPostgresEventLogStorage":
        return cls(inst_data=inst_data, postgres_url=pg_url_from_config(config_value),
                   should_autocreate_tables=config_value.get("should_autocreate_tables", True),
                   token_provider=get_token_provider_from_config(config_value))

    def _store_asset_event(self, conn, event, event_id: int) -> None:
        dagster_event = event.dagster_event
        if not (dagster_event and dagster_event.asset_key and dagster_event.is_step_materialization):
            return super()._store_asset_event(conn, event, event_id)
        values = self._get_asset_entry_values(event, event_id, self.has_secondary_index(ASSET_KEY_INDEX_COLS))
        newer = db.or_(AssetKeyTable.c.last_materialization.is_(None),
                       _STORED_ID < db.bindparam("xdiff_event_id", event_id, type_=db.BigInteger))
        query = (postgresql.insert(AssetKeyTable)
                 .values(asset_key=dagster_event.asset_key.to_string(), **values)
                 .on_conflict_do_update(index_elements=[AssetKeyTable.c.asset_key], set_=dict(**values),
                                        where=newer))
        conn.execute(query)
