# Run config for a per-demo job on a SLURM cluster through dask-jobqueue (pip install dask-jobqueue).
# The dagster-dask executor builds dask_jobqueue.SLURMCluster(**slurm) and submits one Dask task per step.
# Use: dg.execute_job(dg.reconstructable(definitions.human_demo_job_dask), instance, run_config={**run_config_for(...), **this})
# (or the UI/daemon once the Definitions list executors.dask_asset_job(...); docs/deploy.md section 2).
# NOT exercised by a test (no SLURM here); tests/test_deploy_dask.py uses cluster: existing on loopback.
execution:
  config:
    cluster:
      slurm:
        queue: cpu                       # the partition
        account: my-lab
        cores: 4
        processes: 4                     # 4 one-thread Dask workers per job: steps are single-threaded
        memory: 16GB
        walltime: "02:00:00"
        job_extra_directives: ["--exclusive"]
        job_script_prologue:
          - source /shared/xdiff/.venv/bin/activate
          - export MUJOCO_GL=egl OMP_NUM_THREADS=1 XDIFF_OUTPUTS_ROOT=/shared/xdiff/outputs
        n_workers: 8                     # SLURM jobs started up front (cluster.scale)
# Every node needs the same code, venv, DAGSTER_HOME (Postgres dagster.yaml) and the raw/output roots.
