"""PyTorch baseline for `cargo bench -p liploc-train --bench train_step`: the same step
(both encoders forward, symmetric InfoNCE on L2-normalised embeddings with a learnable
logit scale, backward, AdamW with the three parameter groups) on random inputs, with as
many threads as the Rust bench uses. Usage: bench_step.py [THREADS [quick]] (quick: the
small configs only, as LIPLOC_BENCH_QUICK=1 for the Rust bench; LIPLOC_BENCH_ONLY=a,b
times only those configs, as for the Rust bench)"""
import os
import sys
import time

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode
from timm.models.resnet import Bottleneck, ResNet, downsample_conv
from timm.models.vision_transformer import VisionTransformer

threads = int(sys.argv[1]) if len(sys.argv) > 1 else 2
torch.set_num_threads(threads)
torch.manual_seed(0)


class Encoder(nn.Module):
    """A ViT with the release's Linear(width -> 2048), or a ResNet (timm's layout, global
    average pool, no fc), as liploc builds them."""

    def __init__(self, size, dims):
        super().__init__()
        if dims[0] == "resnet":
            _, layers, w = dims
            self.model = ResNet(Bottleneck, layers, stem_width=w, channels=(w, 2 * w, 4 * w, 8 * w),
                                num_classes=0)
            if w != 64:
                # timm's single-conv stem is 64 wide whatever stem_width says; liploc's is
                # w wide, so the stem and the first block's inputs are rebuilt at w.
                m = self.model
                m.conv1, m.bn1 = nn.Conv2d(3, w, 7, 2, 3, bias=False), nn.BatchNorm2d(w)
                m.layer1[0].conv1 = nn.Conv2d(w, w, 1, bias=False)
                m.layer1[0].downsample = downsample_conv(w, 4 * w, 1, 1, norm_layer=nn.BatchNorm2d)
            self.fc, self.features = nn.Identity(), 32 * w
        else:
            width, depth, heads, patch = dims
            self.model = VisionTransformer(img_size=size, patch_size=patch, embed_dim=width,
                                           depth=depth, num_heads=heads, num_classes=0)
            self.fc, self.features = nn.Linear(width, 2048), 2048

    def forward(self, x):
        return self.fc(self.model(x))


class Head(nn.Module):
    def __init__(self, features):
        super().__init__()
        self.projection, self.gelu = nn.Linear(features, 256), nn.GELU()
        self.fc, self.dropout, self.layer_norm = nn.Linear(256, 256), nn.Dropout(0.1), nn.LayerNorm(256)

    def forward(self, x):
        p = self.projection(x)
        return self.layer_norm(self.dropout(self.fc(self.gelu(p))) + p)


def median_seconds(f, reps):
    """The median of `reps` timed calls of `f`, as the Rust bench reports its figures."""
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return sorted(times)[reps // 2]


def selected(name):
    only = os.environ.get("LIPLOC_BENCH_ONLY")
    return only is None or name in only.split(",")


def bench(name, camera, lidar, dims, batch, steps):
    if not selected(name):
        return
    enc_c, enc_l = Encoder(camera, dims), Encoder(lidar, dims)
    head_c, head_l = Head(enc_c.features), Head(enc_l.features)
    logit_scale = nn.Parameter(torch.tensor(1 / 0.07).log())
    opt = torch.optim.AdamW([
        {"params": enc_c.parameters(), "lr": 1e-5},
        {"params": enc_l.parameters(), "lr": 1e-4},
        {"params": [*head_c.parameters(), *head_l.parameters(), logit_scale],
         "lr": 1e-3, "weight_decay": 1e-3},
    ], weight_decay=0.0)
    xc, xl = torch.randn(batch, 3, *camera), torch.randn(batch, 3, *lidar)
    target = torch.arange(batch)

    def step():
        c = nn.functional.normalize(head_c(enc_c(xc)), dim=-1)
        l = nn.functional.normalize(head_l(enc_l(xl)), dim=-1)
        logits = logit_scale.exp().clamp(max=100) * c @ l.t()
        loss = (nn.functional.cross_entropy(logits, target)
                + nn.functional.cross_entropy(logits.t(), target)) / 2
        opt.zero_grad()
        loss.backward()
        opt.step()

    # The step's FLOPs, counted once by torch (matmuls, convolutions and their gradients):
    # speed_table.py turns them into each side's share of the machine's sgemm peak.
    # Its attention backward recomputes the scores (one of the forward's two products),
    # which liploc keeps from the forward instead: that share is printed apart.
    with FlopCounterMode(display=False) as counter:
        step()  # also the warm-up
    recompute = sum(n for op, n in counter.get_flop_counts()["Global"].items()
                    if "scaled_dot_product" in str(op) and "backward" not in str(op)) / 2
    print(f"flops {name:<22} camera {list(camera)} lidar {list(lidar)} batch {batch:>2}: "
          f"{counter.get_total_flops() / 1e9:.2f} GFLOP/step, "
          f"{recompute / 1e9:.2f} of them recomputing attention scores")
    per = median_seconds(step, steps)
    print(f"pytorch {name:<22} camera {list(camera)} lidar {list(lidar)} batch {batch:>2}: "
          f"{per:7.3f} s/step, {batch / per:7.1f} pairs/s")


def infer(name, camera, lidar, dims, batch, reps):
    """Both encoders and heads forward under torch.no_grad() in eval mode (BatchNorm on
    its running statistics), normalised embeddings: the median of `reps` batches, a frame
    being one image and one scan, as the Rust bench's `infer` lines."""
    if not selected(name):
        return
    enc_c, enc_l = Encoder(camera, dims).eval(), Encoder(lidar, dims).eval()
    head_c, head_l = Head(enc_c.features).eval(), Head(enc_l.features).eval()
    xc, xl = torch.randn(batch, 3, *camera), torch.randn(batch, 3, *lidar)

    def run():
        with torch.no_grad():
            nn.functional.normalize(head_c(enc_c(xc)), dim=-1)
            nn.functional.normalize(head_l(enc_l(xl)), dim=-1)

    run()
    per = median_seconds(run, reps)
    print(f"pytorch-infer {name:<22} camera {list(camera)} lidar {list(lidar)} batch {batch:>2}: "
          f"{per:7.3f} s/batch, {batch / per:7.1f} frames/s")


print(f"torch {torch.__version__}, {threads} threads")
quick = len(sys.argv) > 2 and sys.argv[2] == "quick"
bench("resnet_micro", (64, 160), (32, 160), ("resnet", [1, 1, 1, 1], 16), 16, 7)
bench("resnet_nano", (64, 160), (32, 160), ("resnet", [1, 1, 1, 1], 4), 16, 9)
bench("vit_micro", (64, 160), (32, 160), (96, 4, 3, 8), 16, 7)
bench("vit_nano", (64, 160), (32, 160), (32, 1, 2, 8), 16, 9)
infer("resnet_nano", (64, 160), (32, 160), ("resnet", [1, 1, 1, 1], 4), 32, 7)
if not quick:
    bench("vit_small_patch16_224", (224, 224), (224, 224), (384, 12, 6, 16), 8, 3)
    bench("resnet50", (224, 224), (224, 224), ("resnet", [3, 4, 6, 3], 64), 8, 3)
    infer("vit_small_patch16_224", (224, 224), (224, 224), (384, 12, 6, 16), 16, 3)
