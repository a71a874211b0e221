"""Training throughput: crops per second with the real data loader against an in-memory
loader of ready-made batches, so one can see whether loading limits training.

    python -m training.bench --config configs/train.yaml [--set key=value ...] [--steps 30]
        [--workers 0 1 2] [--heads deconv upsample] [--out FILE.json]

Also reports the loader alone (crops/s with no training) for each worker count.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
import time

import torch

from edgemap.config import add_config_args, load_config
from edgemap.fileio import atomic_write_text
from edgemap.schema import class_schema
from training.codec import HeatmapCodec
from training.data import make_loader
from training.model import ModelConfig, SimpleBaseline
from training.loss import heatmap_loss
from training.train import build_datasets, expand_class


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(p, "train.yaml")
    p.add_argument("--steps", type=int, default=30, help="timed steps per measurement")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--heads", nargs="+", default=None, help="heads to compare (default: the config's)")
    p.add_argument("--out", default=None, help="write the figures as JSON")
    return p


def _batches(loader, count):
    """`count` batches, cycling the loader (new passes as needed)."""
    epoch = 0
    while True:
        loader.sampler.set_epoch(epoch)
        for b in loader:
            yield b
            count -= 1
            if count == 0:
                return
        epoch += 1


def time_training(model, batches, steps, warmup) -> tuple[float, float]:
    """(crops per second, CPU seconds of this process per crop) of forward + backward + AdamW
    over an iterator of batches. CPU time is robust on a shared machine; wall time is not."""
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model.train()
    n, t0 = 0, None
    for i, b in enumerate(itertools.islice(batches, warmup + steps)):
        if i == warmup:
            t0, c0, n = time.perf_counter(), time.process_time(), 0
        loss = heatmap_loss(model(b["image"]), b["heatmaps"], b["weights"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        n += b["image"].shape[0]
    return n / (time.perf_counter() - t0), (time.process_time() - c0) / n


def time_loader(batches, steps, warmup) -> tuple[float, float]:
    """(crops per second, CPU seconds of this process per crop) of the loader alone; the CPU
    figure counts the loading work itself only with 0 workers (in-process)."""
    n, t0 = 0, None
    for i, b in enumerate(itertools.islice(batches, warmup + steps)):
        if i == warmup:
            t0, c0, n = time.perf_counter(), time.process_time(), 0
        n += b["image"].shape[0]
    return n / (time.perf_counter() - t0), (time.process_time() - c0) / n


def main(args) -> dict:
    cfg = expand_class(load_config(args.config, args.overrides))
    torch.set_flush_denormal(True)  # as training does
    schema = class_schema(cfg["data"]["cls"])
    m = cfg["model"]
    batch = int(cfg["optim"]["batch_size"])
    figures = {"torch_threads": torch.get_num_threads(), "batch_size": batch,
               "input": f"{m['input_width']}x{m['input_height']}", "backbone": m["backbone"], "runs": []}
    for head in args.heads or [m["head"]]:
        model_cfg = ModelConfig(schema.num_keypoints, m["backbone"], head, list(m["head_channels"]),
                                int(m["input_width"]), int(m["input_height"]))
        codec = HeatmapCodec(model_cfg.input_width, model_cfg.input_height, model_cfg.stride,
                             float(cfg["codec"]["sigma"]))
        train_set, _ = build_datasets(cfg, model_cfg, codec)
        model = SimpleBaseline(model_cfg)
        one = next(_batches(make_loader(train_set, batch, 0, True, 0), 1))
        memory = itertools.repeat(one)
        synthetic, cpu = time_training(model, memory, args.steps, args.warmup)
        figures["runs"].append({"head": head, "loader": "in-memory", "crops_per_s": round(synthetic, 1),
                                "train_cpu_ms_per_crop": round(cpu * 1e3, 2)})
        print(f"{head:9s} in-memory batches         train {synthetic:7.1f} crops/s  "
              f"({cpu * 1e3:6.2f} CPU ms/crop)", flush=True)
        for w in args.workers:
            loader = make_loader(train_set, batch, w, True, 0)
            real, _ = time_training(model, _batches(loader, args.warmup + args.steps), args.steps, args.warmup)
            alone, lcpu = time_loader(_batches(make_loader(train_set, batch, w, True, 0), args.warmup + args.steps),
                                      args.steps, args.warmup)
            run = {"head": head, "loader": f"real, {w} workers", "crops_per_s": round(real, 1),
                   "loader_alone_crops_per_s": round(alone, 1)}
            note = ""
            if w == 0:
                run["loader_cpu_ms_per_crop"] = round(lcpu * 1e3, 2)
                note = f", {lcpu * 1e3:6.2f} CPU ms/crop"
            figures["runs"].append(run)
            print(f"{head:9s} real loader, {w} workers  train {real:7.1f} crops/s  "
                  f"(loader alone {alone:7.1f} crops/s{note})", flush=True)
    if args.out:
        atomic_write_text(args.out, json.dumps(figures, indent=1))
    return figures


if __name__ == "__main__":
    main(get_args_parser().parse_args(sys.argv[1:]))
