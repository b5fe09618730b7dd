"""deploy/batch/: the SLURM script and the workstations' worker command start workers as rig batch needs them."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from rig.batch import THREAD_ENV

BATCH = Path(__file__).resolve().parents[2] / "deploy" / "batch"


def test_the_workstation_workers_are_one_thread_each_with_the_thread_pools_at_one():
    script = (BATCH / "dask-worker.sh").read_text()
    subprocess.run(["sh", "-n", str(BATCH / "dask-worker.sh")], check=True)
    assert re.search(r"exec dask worker \"\$scheduler\" .*--nthreads 1", script)
    exported = set(re.findall(r"([A-Z_]+)=1", script))
    assert set(THREAD_ENV) <= exported, set(THREAD_ENV) - exported


def test_the_slurm_script_parses_its_arguments_without_a_cluster():
    r = subprocess.run([sys.executable, str(BATCH / "slurm_batch.py"), "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert "--jobs" in r.stdout and "--cores" in r.stdout and "--out" in r.stdout
    text = (BATCH / "slurm_batch.py").read_text()
    assert "processes=args.cores" in text and "THREAD_ENV" in text  # one thread per worker process


def test_the_readme_gives_the_commands_and_the_plan():
    readme = (BATCH / "README.md").read_text()
    for needle in ("dask scheduler", "dask-worker.sh", "slurm_batch.py", "rig batch", "--scheduler", "500 recordings"):
        assert needle in readme, needle
