"""DistributedDataParallel under torchrun: two CPU processes (gloo) end with identical, trained weights."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pcreg.training import CHECKPOINT_NAME, init_distributed

WORKER = Path(__file__).with_name("ddp_worker.py")
ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_init_distributed_plain_process(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert init_distributed() == (0, 1)


def test_init_distributed_bad_backend(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ValueError, match="backend must be 'gloo' or 'nccl'"):
        init_distributed("mpi")


def test_ddp_two_cpu_ranks(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    for key in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_addr=127.0.0.1",
           f"--master_port={_free_port()}", str(WORKER), str(tmp_path)]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    initial = [np.load(tmp_path / f"rank{r}_initial.npy") for r in (0, 1)]
    final = [np.load(tmp_path / f"rank{r}_final.npy") for r in (0, 1)]
    assert not np.array_equal(initial[0], initial[1])  # different starts: DDP broadcast rank 0's
    np.testing.assert_array_equal(final[0], final[1])
    assert not np.allclose(final[0], initial[0])
    # 2 pairs over 2 ranks: one step per epoch each, 2 epochs; rank 0 alone wrote the checkpoint
    assert [(tmp_path / f"rank{r}_steps.txt").read_text().split() for r in (0, 1)] == [["2", "2"]] * 2
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [CHECKPOINT_NAME]
    # balance_ranks: the larger pair goes to rank 0 in both epochs, whatever the epoch's order
    big, small = (tmp_path / "names.txt").read_text().split()
    assert [(tmp_path / f"rank{r}_pairs.txt").read_text().split() for r in (0, 1)] == [[big, big], [small, small]]
