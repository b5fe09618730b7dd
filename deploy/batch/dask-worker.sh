#!/bin/sh
# A workstation's Dask workers for rig batch: one process per core, one thread each.
#
#   deploy/batch/dask-worker.sh tcp://SCHEDULER:8786 [N_PROCESSES]
#
# Run it on every workstation that takes part (facetrack installed with the batch extra, and the
# recordings and the output folder at the same paths as on the machine that runs `rig batch`, e.g. an
# NFS mount). The thread pools of BLAS, OpenMP and numba are set to one thread before Python starts:
# a worker is one core, and Dask gives it one task at a time.
set -eu
scheduler=${1:?usage: dask-worker.sh tcp://SCHEDULER:8786 [N_PROCESSES]}
n=${2:-$(nproc)}
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMEXPR_NUM_THREADS=1 \
       VECLIB_MAXIMUM_THREADS=1 NUMBA_NUM_THREADS=1
exec dask worker "$scheduler" --nworkers "$n" --nthreads 1 --memory-limit 2GB --name "$(hostname -s)"
