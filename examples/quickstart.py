"""Quickstart: calibration tokens on a small random ViT, end to end in seconds.

1. build a small timm ViT (random weights: nothing is downloaded),
2. add 8 tokens per block and train only them for a few steps, teaching the
   model to map a shifted "camera" (here: a colour cast plus blur) back to its
   own output on the clean image (the self-supervision of the fisheye recipe),
3. save the tokens, reload them into a fresh copy of the model,
4. show the file size and that tokens-off output equals the original bit for bit.

Run: python examples/quickstart.py [--steps 30]
"""

import argparse
import tempfile
from pathlib import Path

import timm
import torch
import torch.nn.functional as F

import tokenadapt as ta


def new_camera(images: torch.Tensor) -> torch.Tensor:
    """A stand-in for a new camera: warm colour cast and a 3x3 blur. (B,3,H,W) -> same."""
    cast = images * torch.tensor([1.15, 1.0, 0.8]).view(1, 3, 1, 1)
    return F.avg_pool2d(cast, 3, stride=1, padding=1)


def make_model() -> torch.nn.Module:
    """A ViT-S/16 with 6 blocks at 64x64, random weights."""
    return timm.create_model("vit_small_patch16_224", pretrained=False, img_size=64, depth=6, num_classes=0).eval()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30, help="token training steps (default 30)")
    parser.add_argument("--m", type=int, default=8, help="tokens per block (default 8)")
    args = parser.parse_args()

    torch.manual_seed(0)
    model = make_model()
    reference = make_model()  # an untouched copy with the same weights
    reference.load_state_dict(model.state_dict())

    images = torch.rand(16, 3, 64, 64)
    with torch.no_grad():
        original = reference(images)

    tokens = ta.add_calibration_tokens(model, m=args.m)
    print(f"model: {sum(p.numel() for p in reference.parameters()):,} parameters (frozen)")
    print(f"tokens: {tokens.num_parameters():,} trainable parameters ({tokens.num_blocks} blocks x {args.m} x {tokens.dim})")

    optimizer = torch.optim.Adam(tokens.parameters(), lr=1e-2)
    for step in range(args.steps):
        with torch.no_grad(), tokens.disabled():
            target = model(images)  # teacher: the same model, tokens off, clean camera
        loss = F.mse_loss(model(new_camera(images)), target)  # student: tokens on, new camera
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step == 0 or (step + 1) % 10 == 0:
            print(f"step {step + 1:3d}  loss {loss.item():.4f}")

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "new_camera.safetensors"
        size = tokens.save(path, metadata={"camera": "warm cast + blur", "steps": args.steps})
        fresh = make_model()
        fresh.load_state_dict(reference.state_dict())
        loaded = ta.load_calibration_tokens(fresh, path)
        with torch.no_grad():
            same = torch.equal(fresh(new_camera(images)), model(new_camera(images)))
            with loaded.disabled():
                off_equal = torch.equal(fresh(images), original)
        print(f"saved {path.name}: {size:,} bytes ({tokens.num_parameters() * 4:,} bytes of tokens), metadata {ta.read_metadata(path)}")
    print(f"reloaded tokens give identical outputs: {same}")
    print(f"tokens off equals the original model bit for bit: {off_equal}")
    if not (same and off_equal):
        raise SystemExit("quickstart check failed")


if __name__ == "__main__":
    main()
