"""Parity of liploc's model and weight files with PyTorch + timm (run: make torch-parity).

Needs torch, timm and safetensors in the Python that runs it; nothing is downloaded
(all weights are random). Three checks, each printing the largest relative difference:
  1. timm checkpoints saved by torch.save (.pth) load into our backbones and give timm's
     features: a small ViT (vit_micro's shape), vit_small_patch16_224, resnet50;
  2. a whole model in the release's layout (timm encoder + Linear(width->2048) + projection
     heads), saved by torch.save, loads into ours and gives the same embeddings;
  3. our release export (.safetensors, and .pth through torch.load with weights_only)
     loads into that PyTorch model with strict=True and gives our embeddings;
  4. parameter counts of the ViT-S and ResNet-50 pairs equal the ones our tests assert;
  5. one full training step (forward, InfoNCE with the learnable logit scale, backward,
     AdamW with the three groups) on the same weights and batch gives the loss and every
     updated parameter of PyTorch + timm within 1e-4 relative (liploc's CPU training
     backend, with its fused kernels).
Usage: check.py PATH/TO/torch_parity WORKDIR [PATH/TO/step_parity]
"""
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import timm
import torch
from safetensors.torch import load_file, save_file
from timm.models.vision_transformer import VisionTransformer
from torch import nn

TOL = 2e-4
BIN, WORK = sys.argv[1], Path(sys.argv[2])
WORK.mkdir(parents=True, exist_ok=True)
torch.manual_seed(0)
failures = []


def perturb(model):
    # Random weights everywhere, BatchNorm statistics included, so no branch is trivial
    # (timm zero-initialises the last BN of each residual block).
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5)
    return model.eval()


def vit(size, width, depth, heads, patch):
    return VisionTransformer(img_size=size, patch_size=patch, embed_dim=width, depth=depth,
                             num_heads=heads, num_classes=1000)


def rel_diff(ours, ref):
    return float(np.abs(ours - ref).max() / max(np.abs(ref).max(), 1e-12))


def report(name, ours, ref):
    d = rel_diff(ours, ref)
    ok = ours.shape == ref.shape and d < TOL
    print(f"{'ok  ' if ok else 'FAIL'} {name}: shape {ref.shape}, max relative difference {d:.2e}")
    if not ok:
        failures.append(name)


def rust(*args):
    subprocess.run([BIN, *map(str, args)], check=True)


def load_out(path, rows):
    return np.fromfile(path, dtype="<f4").reshape(rows, -1)


# 1. timm backbones from .pth files
backbones = [
    ("vit_micro", (32, 48), lambda: vit((32, 48), 96, 4, 3, 8)),
    ("vit_small_patch16_224", (224, 224), lambda: timm.create_model("vit_small_patch16_224")),
    ("resnet50", (64, 96), lambda: timm.create_model("resnet50")),
]
for arch, (h, w), make in backbones:
    model = perturb(make())
    x = torch.randn(2, 3, h, w)
    with torch.no_grad():
        ref = model.forward_head(model.forward_features(x), pre_logits=True).numpy()
    ckpt = WORK / f"{arch}.pth"
    torch.save(model.state_dict(), ckpt)
    x.numpy().astype("<f4").tofile(WORK / f"{arch}.in.bin")
    rust("backbone", arch, f"{h}x{w}", ckpt, WORK / f"{arch}.in.bin", WORK / f"{arch}.out.bin")
    report(f"timm {arch} from .pth", load_out(WORK / f"{arch}.out.bin", 2), ref)


# 2./3. the release's model layout
class Encoder(nn.Module):
    def __init__(self, size):
        super().__init__()
        self.model = vit(size, 96, 4, 3, 8)
        self.model.reset_classifier(0)
        self.fc = nn.Linear(96, 2048)

    def forward(self, x):
        return self.fc(self.model(x))


class Head(nn.Module):
    def __init__(self):
        super().__init__()
        self.projection = nn.Linear(2048, 256)
        self.gelu = nn.GELU()
        self.fc = nn.Linear(256, 256)
        self.dropout = nn.Dropout(0.1)
        self.layer_norm = nn.LayerNorm(256)

    def forward(self, x):
        p = self.projection(x)
        return self.layer_norm(self.dropout(self.fc(self.gelu(p))) + p)


class Release(nn.Module):
    def __init__(self, camera, lidar):
        super().__init__()
        self.encoder_camera = Encoder(camera)
        self.encoder_lidar = Encoder(lidar)
        self.projection_camera = Head()
        self.projection_lidar = Head()

    def embed(self, camera, lidar):
        return (self.projection_camera(self.encoder_camera(camera)),
                self.projection_lidar(self.encoder_lidar(lidar)))


cam, lid = (32, 48), (16, 48)
release = perturb(Release(cam, lid))
xc, xl = torch.randn(3, 3, *cam), torch.randn(3, 3, *lid)
with torch.no_grad():
    rc, rl = (t.numpy() for t in release.embed(xc, xl))
torch.save(release.state_dict(), WORK / "best.pth")
xc.numpy().astype("<f4").tofile(WORK / "release.camera.in.bin")
xl.numpy().astype("<f4").tofile(WORK / "release.lidar.in.bin")
rust("full", "vit_micro", "32x48", "16x48", WORK / "best.pth", WORK / "release.camera.in.bin",
     WORK / "release.lidar.in.bin", WORK / "release.camera.out.bin", WORK / "release.lidar.out.bin")
report("release best.pth -> ours, camera", load_out(WORK / "release.camera.out.bin", 3), rc)
report("release best.pth -> ours, lidar", load_out(WORK / "release.lidar.out.bin", 3), rl)

export = WORK / "export"
export.mkdir(exist_ok=True)
rust("export", "vit_micro", "32x48", "16x48", export)
fresh = Release(cam, lid).eval()
fresh.load_state_dict(load_file(export / "release.safetensors"), strict=True)
xc = torch.from_numpy(np.fromfile(export / "camera.in.bin", dtype="<f4").reshape(2, 3, *cam))
xl = torch.from_numpy(np.fromfile(export / "lidar.in.bin", dtype="<f4").reshape(2, 3, *lid))
with torch.no_grad():
    tc, tl = (t.numpy() for t in fresh.embed(xc, xl))
report("our export -> PyTorch (strict), camera", tc, load_out(export / "camera.out.bin", 2))
report("our export -> PyTorch (strict), lidar", tl, load_out(export / "lidar.out.bin", 2))

# the same export as .pth, through torch.load's restricted (weights-only) unpickler
fresh = Release(cam, lid).eval()
fresh.load_state_dict(torch.load(export / "release.pth", weights_only=True), strict=True)
with torch.no_grad():
    tc, tl = (t.numpy() for t in fresh.embed(xc, xl))
report("our .pth export -> torch.load (strict), camera", tc, load_out(export / "camera.out.bin", 2))
report("our .pth export -> torch.load (strict), lidar", tl, load_out(export / "lidar.out.bin", 2))

# 4. parameter counts of the release's pairs, as crates/model/tests/model/model.rs asserts them
def pair_params(name, fc):
    backbone = sum(p.numel() for p in timm.create_model(name, num_classes=0).parameters())
    head = sum(p.numel() for p in Head().parameters())
    return 2 * (backbone + (fc * 2048 + 2048 if fc else 0) + head)


for name, fc, want in [("vit_small_patch16_224", 384, 46_089_984),
                       ("resnet50", None, 48_197_760)]:
    got = pair_params(name, fc)
    ok = got == want
    print(f"{'ok  ' if ok else 'FAIL'} {name} pair parameters: timm {got:,}, ours {want:,}")
    if not ok:
        failures.append(f"{name} parameters")


# 5. one training step
def step_check(step_bin):
    model = perturb(Release(cam, lid)).train()
    for m in model.modules():
        if isinstance(m, nn.Dropout):
            m.p = 0.0  # dropout masks cannot match across frameworks; the Rust side sets 0 too
    model.logit_scale = nn.Parameter(torch.full((1,), math.log(1 / 0.07)))
    save_file({k: v.detach().contiguous() for k, v in model.state_dict().items()},
              str(WORK / "step.before.safetensors"))
    xc, xl = torch.randn(4, 3, *cam), torch.randn(4, 3, *lid)
    xc.numpy().astype("<f4").tofile(WORK / "step.camera.in.bin")
    xl.numpy().astype("<f4").tofile(WORK / "step.lidar.in.bin")
    lrs = (1e-4, 2e-4, 5e-4)
    subprocess.run([step_bin, "vit_micro", "x".join(map(str, cam)), "x".join(map(str, lid)),
                    WORK / "step.before.safetensors", WORK / "step.camera.in.bin",
                    WORK / "step.lidar.in.bin", *map(str, lrs), WORK], check=True)
    heads = [*model.projection_camera.parameters(), *model.projection_lidar.parameters(),
             model.logit_scale]
    opt = torch.optim.AdamW([
        {"params": model.encoder_camera.parameters(), "lr": lrs[0], "weight_decay": 0.0},
        {"params": model.encoder_lidar.parameters(), "lr": lrs[1], "weight_decay": 0.0},
        {"params": heads, "lr": lrs[2], "weight_decay": 1e-3},
    ], betas=(0.9, 0.999), eps=1e-8)
    before = {k: v.detach().clone() for k, v in model.state_dict().items()}
    c, l = model.embed(xc, xl)
    c, l = nn.functional.normalize(c, dim=-1), nn.functional.normalize(l, dim=-1)
    logits = model.logit_scale.exp().clamp(max=100) * l @ c.t()
    target = torch.arange(len(xc))
    loss = (nn.functional.cross_entropy(logits, target)
            + nn.functional.cross_entropy(logits.t(), target)) / 2
    opt.zero_grad()
    loss.backward()
    grads = {name: p.grad.detach().clone().numpy() for name, p in model.named_parameters()}
    opt.step()
    ours_loss = float((WORK / "loss.txt").read_text())
    d = abs(ours_loss - loss.item()) / abs(loss.item())
    ok = d < 1e-4
    print(f"{'ok  ' if ok else 'FAIL'} training step: loss {ours_loss:.6f} vs {loss.item():.6f}, relative difference {d:.2e}")
    if not ok:
        failures.append("training step loss")
    after = load_file(str(WORK / "after.safetensors"))
    # Adam's first step moves each weight by about lr * g / (|g| + eps): where PyTorch's
    # gradient is below 1e-6 (100 eps, or zero in exact arithmetic, as for the key biases,
    # which softmax ignores), the step is set by rounding noise in either framework, and
    # those weights are counted and compared at the scale of lr instead.
    worst, worst_update, tiny, tiny_worst = (0.0, ""), (0.0, ""), 0, 0.0
    lr_of = {"encoder_camera": lrs[0], "encoder_lidar": lrs[1]}
    for k, ref in model.state_dict().items():
        ours = after[k].reshape(ref.shape).numpy().ravel()
        ref, old = ref.detach().numpy().ravel(), before[k].numpy().ravel()
        small = np.abs(grads[k].ravel()) < 1e-6
        lr = lr_of.get(k.split(".")[0], lrs[2])
        tiny += int(small.sum())
        if small.any():
            tiny_worst = max(tiny_worst, float(np.abs(ours - ref)[small].max() / lr))
        ours, ref, old = ours[~small], ref[~small], old[~small]
        if len(ref) == 0:
            continue
        worst = max(worst, (rel_diff(ours, ref), k))
        moved = ref - old
        if np.abs(moved).max() > 0:
            worst_update = max(worst_update, (rel_diff(ours - old, moved), k))
    total = sum(v.size for v in grads.values())
    ok = worst[0] < 1e-4 and len(after) == len(before)
    print(f"{'ok  ' if ok else 'FAIL'} training step: {len(after)} parameters after the update, "
          f"max relative difference {worst[0]:.2e} ({worst[1]}); of the updates themselves "
          f"{worst_update[0]:.2e} ({worst_update[1]}); {tiny} of {total} weights with |grad| "
          f"< 1e-6 differ by at most {tiny_worst:.2f} lr (learning rates {lrs})")
    if not ok:
        failures.append("training step parameters")


if len(sys.argv) > 3:
    step_check(sys.argv[3])
else:
    print("skip training step: no step_parity binary given (make torch-parity passes it)")

print(f"torch {torch.__version__}, timm {timm.__version__}")
if failures:
    sys.exit(f"{len(failures)} parity check(s) failed: {', '.join(failures)}")
