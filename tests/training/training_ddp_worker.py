"""One rank of the two-process gloo test (run by torch.multiprocessing.spawn)."""
import dataclasses
import os

import torch


def worker(rank: int, world: int, port: int, work_dir: str, out_dir: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    import training_double as d
    from sgetaichi.training import Trainer
    from sgetaichi.training import distributed as dist_mod
    from sgetaichi.training.evaluate import evaluate_config

    ctx = dist_mod.init_distributed("cpu")
    assert ctx.rank == rank and ctx.world_size == world
    seen = []

    def collate(items):
        seen.extend((it["scene"] if isinstance(it["scene"], str) else it["scene"][0],
                     int(it["frame_index"]) if not isinstance(it["frame_index"], list) else it["frame_index"][0])
                    for it in items)
        return d.collate(items)

    comp = dataclasses.replace(d.COMPONENTS, collate=collate)
    cfg = d.base_config(single={"max_iters": 4}, multi={"max_iters": 2, "clip_len": 2}, checkpoint_interval=3,
                        ema={"enabled": True})
    trainer = Trainer(cfg, work_dir, comp, ctx)
    init = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    history = trainer.run()
    train_seen = list(seen)
    results = evaluate_config(cfg, trainer.model, d.COMPONENTS, ctx, trainer.class_table)
    torch.save({"init": init, "final": trainer.model.state_dict(), "ema": trainer.ema.module.state_dict(),
                "seen": train_seen, "losses": [h["loss"] for h in history], "results": results},
               os.path.join(out_dir, f"rank{rank}.pt"))
    dist_mod.cleanup(ctx)
