# $DAGSTER_HOME/dagster.yaml for a lab deployment: every storage in one Postgres database.
# Exercised by tests/test_deploy_postgres.py (a throwaway PostgreSQL 15 started by the test).
# Needs `dagster-postgres` (same release line as dagster: dagster 1.13.x <-> dagster-postgres 0.29.x).
# The event log is dagster-postgres' own with one fix
# (assets_defs/postgres_storage.py): concurrent per-demo runs could move an asset's "latest
# materialization" backwards, and the downstream assets of that run then stayed unsynced.
run_storage:
  module: dagster_postgres.run_storage
  class: PostgresRunStorage
  config:
    postgres_db: &xdiff_postgres_db
      hostname: { env: DAGSTER_PG_HOST }
      port: { env: DAGSTER_PG_PORT }
      username: { env: DAGSTER_PG_USER }
      password: { env: DAGSTER_PG_PASSWORD }
      db_name: { env: DAGSTER_PG_DB }
      # dagster-postgres talks psycopg2; SQLAlchemy 2.1 maps a bare "postgresql" to psycopg 3.
      scheme: postgresql+psycopg2
event_log_storage:
  module: assets_defs.postgres_storage
  class: OrderedPostgresEventLogStorage
  config:
    postgres_db: *xdiff_postgres_db
schedule_storage:
  module: dagster_postgres.schedule_storage
  class: PostgresScheduleStorage
  config:
    postgres_db: *xdiff_postgres_db

# Every run request (sensor, schedule, UI backfill) is queued; the daemon starts at most
# max_concurrent_runs, and the per-kind limits keep training to one run while demos stream in.
# The tags are set on the jobs in assets_defs/jobs.py.
run_coordinator:
  module: dagster.core.run_coordinator
  class: QueuedRunCoordinator
  config:
    max_concurrent_runs: 16
    tag_concurrency_limits:
      - key: xdiff/kind
        value: per_demo
        limit: 12
      - key: xdiff/kind
        value: training
        limit: 1
      - key: xdiff/kind
        value: evaluation
        limit: 1
    dequeue_use_threads: true
    dequeue_num_workers: 4

# One machine: each run in its own process. On Kubernetes the Helm chart replaces this with
# K8sRunLauncher (deploy/helm-values.yaml).
run_launcher:
  module: dagster.core.launcher
  class: DefaultRunLauncher

# The daemon fails runs whose worker died (no heartbeat) and retries failed runs once.
run_monitoring:
  enabled: true
  start_timeout_seconds: 300
  max_resume_run_attempts: 0
  poll_interval_seconds: 60
run_retries:
  enabled: true
  max_retries: 1

sensors:
  use_threads: true
  num_workers: 4
schedules:
  use_threads: true
  num_workers: 2

telemetry:
  enabled: false
