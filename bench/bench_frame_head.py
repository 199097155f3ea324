"""Does the warp carry the arm? A model's frame head on moving and static pixels, beside the true motion.

    uv run python bench/bench_frame_head.py runs/work/train-<key>/model --dataset runs/data/tabletop-push-explore \
        [--windows 16] [--grid frame_head.png]

Teacher-forced one-step predictions on held-out windows (the split `ghvae eval video` scores), as a
training step makes them. Moving pixels: those that change by more than 0.05 from x_t to x_{t+1}. Prints
- the true motion: per transition, the integer shift of x_t (within +-6 px) that best matches x_{t+1} on
  its moving pixels, and how long those shifts are;
- the frame head's mean mask (1: x_t moved along the flow; 0: re-synthesised colours) and flow length
  on moving and on static pixels: a warp that carries the arm has a mask near 1 and a flow as long
  as the motion there;
- the one-step squared error, its share on moving pixels, and copy-last-frame's error.
With --grid, a picture per window: x_t, x_{t+1}, the prediction, the mask, |flow| (white: 3 px), the
error (x20).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import torch

from ghvae.checkpoint import checkpoint_context, load_model, read_manifest
from ghvae.data.windows import WindowDataset
from ghvae.model import FrameHead

MOVING = 0.05  # a pixel moves when some channel changes by more than this from x_t to x_{t+1}
MAX_SHIFT = 6


def best_shift(x_t: torch.Tensor, x_next: torch.Tensor, moving: torch.Tensor) -> float:
    """Length of the integer shift of x_t [3, H, W] that best matches x_next on the moving pixels."""
    best = (float("inf"), 0.0)
    for dy in range(-MAX_SHIFT, MAX_SHIFT + 1):
        for dx in range(-MAX_SHIFT, MAX_SHIFT + 1):
            moved = torch.roll(x_t, (dy, dx), (1, 2))
            error = float(((moved - x_next).abs().amax(0) * moving).sum())
            best = min(best, (error, float(np.hypot(dx, dy))))
    return best[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--windows", type=int, default=16)
    parser.add_argument("--grid", type=Path)
    args = parser.parse_args()

    model, _ = load_model(args.model)
    model.eval()
    heads = [m for m in model.modules() if isinstance(m, FrameHead) and m.mode != "direct"]
    if not heads:
        raise SystemExit(f"{args.model}: its output is 'direct': no mask or flow to look at")
    context = checkpoint_context(read_manifest(args.model), None)
    data = WindowDataset(
        args.dataset, split="val", resolution=model.config.resolution, context=context, horizon=1
    )
    picks = np.linspace(0, len(data) - 1, min(args.windows, len(data))).astype(int).tolist()
    frames = torch.stack([data[i]["frames"] for i in picks]).float() / 255  # [N, context + 1, 3, H, W]
    actions = torch.stack([data[i]["actions"] for i in picks])

    inputs: dict[str, torch.Tensor] = {}
    heads[0].register_forward_hook(lambda _, args_, out: inputs.update(y=args_[0], frame=args_[1], out=out))
    torch.manual_seed(0)  # the posterior's sample of z, as a training step draws it
    with torch.no_grad():
        model.loss(frames, actions, context)
        _, _, mask, flow = heads[0].parts(inputs["y"], inputs["frame"])
    x_t, truth, prediction = frames[:, -2], frames[:, -1], inputs["out"].float()
    moving = ((truth - x_t).abs().amax(1, keepdim=True) > MOVING).float()
    static = 1 - moving
    length = flow.float().norm(dim=1, keepdim=True) if flow is not None else torch.zeros_like(mask)
    error = (prediction - truth).square().mean(1, keepdim=True)
    shifts = [best_shift(x_t[i], truth[i], moving[i, 0]) for i in range(len(picks)) if moving[i].sum() >= 10]

    def mean_on(x: torch.Tensor, where: torch.Tensor) -> float:
        return float((x.float() * where).sum() / where.sum().clamp(min=1))

    report = {
        "windows": len(picks),
        "moving_share": float(moving.mean()),
        "true_shift_px": {"mean": float(np.mean(shifts)), "median": float(np.median(shifts))},
        "true_shift_3px_or_more": float(np.mean(np.array(shifts) >= 3)),
        "mask": {"moving": mean_on(mask, moving), "static": mean_on(mask, static)},
        "flow_px": {"moving": mean_on(length, moving), "static": mean_on(length, static)},
        "mse": float(error.mean()),
        "mse_share_moving": float((error * moving).sum() / error.sum()),
        "copy_last_mse": float((x_t - truth).square().mean()),
    }
    print(json.dumps(report, indent=1))
    if args.grid:
        rows = []
        for i in range(len(picks)):
            grey = lambda x: x.float().clamp(0, 1).expand(3, -1, -1)  # noqa: E731
            tiles = [x_t[i], truth[i], prediction[i], grey(mask[i]), grey(length[i] / 3), grey(error[i] * 20)]
            rows.append(torch.cat(tiles, 2))
        image = (torch.cat(rows, 1).permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        cv2.imwrite(
            str(args.grid), cv2.resize(image[..., ::-1], None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
        )
        print(f"grid: {args.grid}")


if __name__ == "__main__":
    main()
