"""Run under torchrun by tests/test_data_parallel.py: train several small configs in one process
group (one start-up for all trainer families), and let rank 0 save what each rank ended with."""

from __future__ import annotations

import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from conftest import compose  # noqa: E402
from nmdp_torch import distributed  # noqa: E402
from nmdp_torch.trainers import build_trainer  # noqa: E402


def main(spec_path: str, out_dir: str) -> None:
    torch.set_num_threads(1)
    distributed.init()
    rank = distributed.world()[0]
    results = {}
    for name, overrides in json.load(open(spec_path)).items():
        trainer = build_trainer(compose(*overrides, "progress=false"), os.path.join(out_dir, name))
        if name.startswith("desync") and rank == 1:   # one ulp off on one rank: the check must see it
            with torch.no_grad():
                p = trainer.parameters()[0].view(-1)
                p[0] = torch.nextafter(p[0], p[0] + 1)
        try:
            trainer.fit()
            status = "ok"
        except distributed.OutOfSyncError as e:     # raised on every rank alike: the group stays usable
            status = str(e)
        params = {n: p.detach().clone() for n, p in trainer.named_parameters()}
        everyone = [None] * trainer.world_size
        torch.distributed.all_gather_object(everyone, params)
        if rank == 0:
            torch.save(everyone, os.path.join(out_dir, f"{name}.pt"))
        results[name] = {"status": status, "iterations": trainer.iteration}
    if rank == 0:
        json.dump(results, open(os.path.join(out_dir, "results.json"), "w"))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
    distributed.exit_worker()
