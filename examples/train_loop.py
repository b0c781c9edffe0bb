"""Run: python examples/train_loop.py examples/mixture.toml --steps 5   (after ovla-data demo)

A plain PyTorch loop on ``ovla_data.mix.MixtureDataset``: the mixed sequence of robot steps and
image-text pairs (nothing materialised), batched by a ``DataLoader`` with ``collate``, trains a
tiny conv net that looks at the image of each sample's box camera and predicts the target's box
in 0-1 coordinates (samples whose target is not visible carry no box and are left out of the
loss). It is a smoke test of the data path, not a model worth training. The mixture is a
mixture TOML (``examples/mixture.toml`` reads the sets of ``ovla-data demo --out demo``) or
``--robot``/``--vl`` shard sets at ``--ratio``, e.g. ``--robot demo-steps/reviewed-episodes
--vl demo-steps/reviewed-images`` after ``examples/demo_steps.py``. At the end it saves a
checkpoint with the dataset's ``state_dict()`` beside the model's and optimizer's; ``--resume``
loads it and continues at the exact next sample, so ``--steps 2`` then ``--steps 4 --resume``
prints the same steps 3 and 4 as one ``--steps 4`` run. CPU only; the loader reads in the main
process, where the dataset tracks its own position.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader

from ovla_data.mix import MixtureDataset, collate, spec_from_flags

INPUT = (48, 64)  # (height, width) every image is resized to


class TinyBoxNet(nn.Module):
    """RGB image -> (x1, y1, x2, y2) in 0-1 of the image's width and height."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 8, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(8, 16, 3, stride=2, padding=1), nn.ReLU(),
            nn.AdaptiveAvgPool2d((3, 4)), nn.Flatten())
        self.head = nn.Linear(16 * 3 * 4, 4)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.head(self.features(images)))


def inputs_and_targets(batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The box camera's image of each sample (resized, 0-1), its box / (w, h, w, h) and a mask
    of the samples that have a box at all."""
    images, targets, mask = [], [], []
    for i, cameras in enumerate(batch["cameras"]):
        camera = batch["box_camera"][i] or cameras[0]
        k = cameras.index(camera)
        image = batch["images"][i][k].float().unsqueeze(0) / 255.0  # uint8 (3, H, W) RGB
        images.append(F.interpolate(image, size=INPUT, mode="bilinear", align_corners=False))
        box = batch["box"][i]  # [x1, y1, x2, y2] pixels on that camera, or None
        w, h = batch["widths"][i][k], batch["heights"][i][k]
        targets.append(torch.tensor([0.0] * 4 if box is None else
                                    [box[0] / w, box[1] / h, box[2] / w, box[3] / h]))
        mask.append(box is not None)
    return torch.cat(images), torch.stack(targets), torch.tensor(mask)


def endless(loader: DataLoader) -> Iterator[dict]:
    """Batches across epochs: at the end of one, the dataset moves to the next by itself."""
    while True:
        yield from loader


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("spec", nargs="?", type=Path, help="a mixture TOML (or --robot/--vl)")
    parser.add_argument("--robot", type=Path, help="annotated/reviewed robot steps (anchor)")
    parser.add_argument("--vl", type=Path, help="annotated/reviewed image-text captures")
    parser.add_argument("--ratio", default="10:1", help="robot : image-text samples")
    parser.add_argument("--steps", type=int, default=5, help="optimizer steps in all")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--lr", type=float, default=1e-2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint", type=Path, default=Path("train-loop.pt"),
                        help="written at the end; read with --resume")
    parser.add_argument("--resume", action="store_true", help="continue from --checkpoint")
    args = parser.parse_args()
    if args.spec is not None and (args.robot or args.vl):
        parser.error("give a mixture TOML or --robot/--vl, not both")
    if args.spec is None and not (args.robot or args.vl):
        parser.error("give a mixture TOML, or --robot and/or --vl shard sets")

    torch.manual_seed(args.seed)
    spec = args.spec if args.spec is not None else spec_from_flags(
        robot=args.robot, vl=args.vl, ratio=args.ratio, seed=args.seed)
    # block_size = batch size: each batch is one contiguous block of the mixed sequence.
    dataset = MixtureDataset(spec, block_size=args.batch_size)
    loader = DataLoader(dataset, batch_size=args.batch_size, collate_fn=collate, num_workers=0)
    model = TinyBoxNet()
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    print(f"mixture: {dataset.length} samples per epoch, counts {dataset.mixture.counts()}")

    step = 0
    if args.resume:
        checkpoint = torch.load(args.checkpoint, weights_only=True)
        model.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        dataset.load_state_dict(checkpoint["data"])  # refuses another mixture's state
        step = checkpoint["step"]
        data = checkpoint["data"]
        print(f"resumed at step {step}: epoch {data['epoch']} position {data['position']}")

    batches = endless(loader)
    while step < args.steps:
        batch = next(batches)
        images, targets, mask = inputs_and_targets(batch)
        step += 1
        kinds = " ".join(f"{k} {batch['kind'].count(k)}" for k in ("robot_step", "image"))
        indices = batch["index"].tolist()
        if not mask.any():
            print(f"step {step} indices {indices} ({kinds}): no visible target, skipped")
            continue
        loss = F.smooth_l1_loss(model(images)[mask], targets[mask], beta=0.05)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        print(f"step {step} loss {loss.item():.4f} indices {indices} ({kinds})")

    # The dataset's state is a few integers: where the next sample of the sequence is.
    data = dataset.state_dict()
    torch.save({"step": step, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "data": data}, args.checkpoint)
    print(f"saved {args.checkpoint} at step {step}: epoch {data['epoch']} "
          f"position {data['position']}")


if __name__ == "__main__":
    main()
