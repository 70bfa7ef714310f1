# Values for the official Dagster Helm chart (helm repo add dagster https://dagster-io.github.io/helm;
# helm upgrade --install dagster dagster/dagster --version <dagster version> -f deploy/helm-values.yaml).
# NOT exercised by a test here (no Kubernetes cluster on the build machine). The storage, queue, monitoring
# and retry parts mirror deploy/dagster.yaml, which tests/test_deploy_postgres.py runs with a real daemon.
# Known gap: the chart writes dagster-postgres' stock event-log storage into the instance, without the
# ordering fix of deploy/dagster.yaml (assets_defs/postgres_storage.py, docs/deploy.md section 1); concurrent
# per-demo runs can then leave a downstream asset spuriously unsynced (a re-run of that step fixes it).
global:
  postgresqlSecretName: dagster-postgresql-secret   # key postgresql-password, created by the lab
generatePostgresqlPasswordSecret: false
postgresql:
  enabled: false                                    # the lab's own Postgres (the test runs PostgreSQL 15)
  postgresqlHost: postgres.lab.internal
  postgresqlUsername: dagster
  postgresqlDatabase: dagster
  service:
    port: 5432
dagster-user-deployments:
  enabled: true
  deployments:
    - name: xdiff
      image: { repository: registry.lab.internal/xdiff, tag: latest, pullPolicy: IfNotPresent }
      dagsterApiGrpcArgs: ["--module-name", "assets_defs.definitions"]
      port: 3030
      env:
        - { name: XDIFF_RAW_ROOT, value: /data/raw }             # POSIX: a shared volume (docs/deploy.md)
        - { name: XDIFF_OUTPUTS_ROOT, value: /data/outputs }     # or s3://bucket/outputs (needs s3fs, AWS_*)
        - { name: MUJOCO_GL, value: egl }
      includeConfigInLaunchedRuns:
        enabled: true                                            # run pods get this env and these volumes
      volumes:
        - { name: lab-data, persistentVolumeClaim: { claimName: xdiff-data } }
      volumeMounts:
        - { name: lab-data, mountPath: /data }
runLauncher:
  type: K8sRunLauncher
  config:
    k8sRunLauncher:
      envVars: [XDIFF_RAW_ROOT, XDIFF_OUTPUTS_ROOT, MUJOCO_GL]
      volumes:
        - { name: lab-data, persistentVolumeClaim: { claimName: xdiff-data } }
      volumeMounts:
        - { name: lab-data, mountPath: /data }
      runK8sConfig:
        containerConfig:
          resources: { requests: { cpu: "1", memory: 2Gi } }
dagsterDaemon:
  enabled: true
  runCoordinator:
    enabled: true
    type: QueuedRunCoordinator
    config:
      queuedRunCoordinator:
        maxConcurrentRuns: 16
        tagConcurrencyLimits:
          - { key: xdiff/kind, value: per_demo, limit: 12 }
          - { key: xdiff/kind, value: training, limit: 1 }
          - { key: xdiff/kind, value: evaluation, limit: 1 }
  runMonitoring:
    enabled: true
    startTimeoutSeconds: 300
    pollIntervalSeconds: 60
  runRetries:
    enabled: true
    maxRetries: 1
telemetry:
  enabled: false
