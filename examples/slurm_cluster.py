"""A Dask cluster for `ddscbf-gp sweep ... --cluster examples/slurm_cluster.py:make_cluster` on Slurm.

Needs `pip install dask-jobqueue` on the login node and the same Python environment (with
ddscbf-gp installed) on the compute nodes. Each Slurm job runs `processes` Dask workers of one torch
thread each; `scale(jobs=...)` asks for that many jobs. For PBS use `dask_jobqueue.PBSCluster`
with the same arguments. User system files are shipped with each task; modules they import must be
on the workers' PYTHONPATH (`job_script_prologue=["export PYTHONPATH=/path/to/your/code"]`).
"""

from __future__ import annotations


def make_cluster():
    from dask_jobqueue import SLURMCluster

    cluster = SLURMCluster(
        queue="normal",
        cores=8,  # CPU cores per job
        processes=8,  # Dask workers per job: one core and one torch thread each
        memory="32GB",  # per job; each task's data collection stays within [data] memory_mb
        walltime="02:00:00",
        job_script_prologue=["export OMP_NUM_THREADS=1"],
    )
    cluster.scale(jobs=4)
    return cluster
