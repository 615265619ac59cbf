"""Data-parallel training: two CPU processes (gloo) give the result of one process with
the same global batch."""

from __future__ import annotations

import os
import socket
from dataclasses import replace
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from madg.learn.config import ModelConfig, TrainConfig
from madg.learn.train import train
from madg.testing import goal_seeking

CFG = TrainConfig(
    model=ModelConfig(policy_hidden=16, policy_layers=1, cost_hidden=8, cost_layers=1,
                      dynamics_hidden=16, dynamics_layers=1, embedding_dim=3),
    epochs=2, batch_size=32, patience=0, val_observed=4, val_adapt_steps=3,
    figure_episodes=0, dtype="float64",
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        res = train(goal_seeking(E=10, T=8), CFG, Path(out) / "run")
        torch.save({"model": res.model.state_dict(), "history": res.history},
                   Path(out) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_two_processes_match_one_with_the_same_global_batch(tmp_path: Path) -> None:
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        single = train(goal_seeking(E=10, T=8), CFG)
    finally:
        torch.set_num_threads(threads)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    for k, v in single.model.state_dict().items():
        torch.testing.assert_close(r0["model"][k], v, rtol=1e-9, atol=1e-11, msg=k)
        torch.testing.assert_close(r1["model"][k], r0["model"][k], rtol=0, atol=0, msg=k)
    for a, b in zip(r0["history"], single.history, strict=True):
        for col in ("train_total", "train_dynamics", "train_ece", "val_total", "val_ade"):
            assert abs(a[col] - b[col]) <= 1e-9 * max(1.0, abs(b[col])), col
    # only rank 0 wrote the run
    assert (tmp_path / "run" / "last.pt").exists()
    assert replace(CFG) == CFG
