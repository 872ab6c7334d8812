"""Trains TouchWalker-MotionNet on a `dataset build` output and exports it.

    python -m touchwalker_train.train --data build/dataset --run runs/main --steps 40000 \
        --export ../motionnet.onnx
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import data as data_module
from .export import export_with_sidecar
from .fk import ForwardKinematics
from .losses import Layout, evaluate, losses
from .model import MotionNet, NormalisedMotionNet, config_for

DEFAULT_WEIGHTS = {"rec": 1.0, "fk": 50.0, "dir": 10.0, "ct": 100.0, "ct_trans": 100.0}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset directory (manifest.json + dataset.safetensors)")
    p.add_argument("--run", required=True, help="run directory for checkpoints and logs")
    p.add_argument("--steps", type=int, default=40000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--lr", type=float, default=3e-4, help="peak learning rate (the paper: 1e-4, constant)")
    p.add_argument("--lr-min", type=float, default=1e-5, help="cosine decay floor; equal to --lr for a constant rate")
    p.add_argument("--weight-decay", type=float, default=2.5e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--input-noise", type=float, default=0.05, help="std of Gaussian noise on normalised r and c")
    p.add_argument("--checkpoint-every", type=int, default=2000)
    p.add_argument("--resume", action="store_true", help="continue from the run's checkpoint")
    p.add_argument("--init", help="start from this checkpoint's weights and normalisation (fine-tuning; new schedule)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--export", help="write the ONNX model here (and <name>.json beside it)")
    p.add_argument("--no-transnet", action="store_true", help="ablation: PoseNet predicts the root too")
    p.add_argument("--no-gru", action="store_true", help="ablation: fully connected TransNet and gating")
    for name in DEFAULT_WEIGHTS:
        p.add_argument(f"--w-{name.replace('_', '-')}", type=float, default=DEFAULT_WEIGHTS[name], help=f"weight of L_{name} (0 drops it)")
    return p.parse_args(argv)


def normalisation(values: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sample = values[rows[:: max(1, len(rows) // 200_000)]].astype(np.float64)
    mean, std = sample.mean(0), sample.std(0)
    std = np.where(std < 1e-3, 1.0, std)
    return mean.astype(np.float32), std.astype(np.float32)


def restore(args, model, optimiser, checkpoint: Path) -> tuple[int, float]:
    """Resumes from the run's checkpoint (`--resume`) or starts from `--init`'s weights; the
    step and training time reached so far."""
    if args.resume and checkpoint.exists():
        state = torch.load(checkpoint, weights_only=False)
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        torch.set_rng_state(state["torch_rng"])
        print(f"resumed {checkpoint} at step {state['step']}")
        return state["step"], state["elapsed_secs"]
    if args.init:
        model.load_state_dict(torch.load(args.init, weights_only=False)["model"])
        print(f"initialised from {args.init}")
    return 0, 0.0


def main(argv=None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    run = Path(args.run)
    run.mkdir(parents=True, exist_ok=True)
    ds = data_module.load(args.data)
    train_rows, val_rows, held_files = data_module.split(ds)
    if len(val_rows) == 0:
        val_rows = train_rows[:1024]
    layout = Layout.from_manifest(ds.manifest)
    fk = ForwardKinematics(ds.manifest["skeleton"])
    config = config_for(ds.manifest, transnet=not args.no_transnet, gru=not args.no_gru)
    x_mean, x_std = normalisation(ds.x, train_rows)
    y_mean, y_std = normalisation(ds.y, train_rows)
    model = NormalisedMotionNet(MotionNet(config), x_mean, x_std, y_mean, y_std)
    optimiser = torch.optim.AdamW(model.net.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    weights = {k: getattr(args, f"w_{k}") for k in DEFAULT_WEIGHTS}
    checkpoint = run / "checkpoint.pt"
    step, elapsed = restore(args, model, optimiser, checkpoint)
    rng = np.random.default_rng(args.seed + step)
    noise_mask = torch.zeros(ds.x.shape[1])
    noise_mask[ds.segment("input", "r").start :] = 1.0  # r and c: what the model feeds itself
    y_std_t = model.y_std
    log = open(run / "log.jsonl", "a")

    def save():
        torch.save(
            {"model": model.state_dict(), "optimiser": optimiser.state_dict(), "step": step, "elapsed_secs": elapsed,
             "torch_rng": torch.get_rng_state(), "config": config.to_dict(), "args": vars(args)},
            checkpoint,
        )

    bar = tqdm(total=args.steps, initial=step, desc="training", unit="step", mininterval=10)
    started = time.time() - elapsed
    while step < args.steps:
        progress = step / max(1, args.steps)
        for group in optimiser.param_groups:
            group["lr"] = args.lr_min + 0.5 * (args.lr - args.lr_min) * (1 + np.cos(np.pi * progress))
        idx = rng.choice(train_rows, size=args.batch)
        xb, yb = torch.from_numpy(ds.x[idx]), torch.from_numpy(ds.y[idx])
        if args.input_noise > 0:
            xb = xb + torch.randn_like(xb) * noise_mask * model.x_std * args.input_noise
        parts = losses(layout, fk, xb, model(xb), yb, y_std_t)
        total = sum(weights[k] * v for k, v in parts.items() if weights[k] > 0)
        optimiser.zero_grad(set_to_none=True)
        total.backward()
        optimiser.step()
        step += 1
        bar.update(1)
        if step % 100 == 0:
            bar.set_postfix({k: f"{float(v.detach()):.4f}" for k, v in parts.items()})
        if step % args.checkpoint_every == 0 or step == args.steps:
            elapsed = time.time() - started
            val = evaluate(model, layout, fk, ds.x, ds.y, val_rows[:: max(1, len(val_rows) // 20000)], y_std_t)
            log.write(json.dumps({"step": step, "elapsed_secs": elapsed, "validation": val}) + "\n")
            log.flush()
            save()
    bar.close()
    elapsed = time.time() - started
    validation = evaluate(model, layout, fk, ds.x, ds.y, val_rows, y_std_t)
    print("validation (teacher forced):", json.dumps(validation))
    if args.export:
        onnx_path = Path(args.export)
        worst = export_with_sidecar(
            model, onnx_path, ds, args=vars(args), config=config.to_dict(), steps=step, duration_secs=elapsed,
            train_rows=train_rows, val_rows=val_rows, held_files=held_files, validation=validation,
        )
        print(f"exported {onnx_path} (parity max abs diff {worst:.2e}) and {onnx_path.with_suffix('.json')}")
    print(f"done: {step} steps in {elapsed / 60:.1f} min")


if __name__ == "__main__":
    main()
