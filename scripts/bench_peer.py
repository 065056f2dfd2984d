#!/usr/bin/env python3
"""The PyTorch peer of tools/depth_bench: the same network (ResNet-18 encoder with Monodepth2's input
normalisation, a ConvLSTM on the bottleneck with ELU activations, the Monodepth2-style decoder with
reflection padding, nearest upsampling and four sigmoid heads), timed with the same input sizes,
batches and thread counts, eager mode. Written for this project (not Monodepth2's code).

    LD_PRELOAD=/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4 /usr/bin/python3 scripts/bench_peer.py \
        [--sizes paper,shipped] [--variants recurrent,image] [--batches 1,8] [--threads 1,2] \
        [--precisions fp32,bf16] [--steps 20]
    ... scripts/bench_peer.py --train [--sizes paper] [--batches 4] [--threads 2] [--precisions fp32] [--steps 10]

bf16 = torch.autocast("cpu", dtype=torch.bfloat16) with channels_last model and input (PyTorch's best
CPU setting here).

--train times a stage-2 training step instead, the peer of `depth_bench --train`: the recurrent depth
network and a pose network (ResNet-18 on the two frames' 6 channels, Monodepth2's pose decoder),
Monodepth2's self-supervised objective (per-pixel minimum of SSIM + L1 reprojection over the two
neighbours with auto-masking, edge-aware smoothness, four scales upsampled to full resolution),
backward and Adam, the ConvLSTM state carried (detached) from the previous step, float32 (with
--precisions bf16 as well: the forward passes under bf16 autocast, the losses in float32; what
mixed-precision training would give the peer). Prints the same columns as depth_bench: the median
step time of --steps after 3 warm-ups. Needs Debian's python3-torch and python3-torchvision (weights=None: nothing is downloaded).
"""
import argparse
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision

DECODER_CHANNELS = [16, 32, 64, 128, 256]
ENCODER_CHANNELS = [64, 64, 128, 256, 512]


class Encoder(nn.Module):
    def __init__(self):
        super().__init__()
        r = torchvision.models.resnet18(weights=None)
        self.conv1, self.bn1, self.maxpool = r.conv1, r.bn1, r.maxpool
        self.layers = nn.ModuleList([r.layer1, r.layer2, r.layer3, r.layer4])

    def forward(self, image):
        x = F.relu(self.bn1(self.conv1((image - 0.45) / 0.225)))
        features = [x]
        x = self.maxpool(x)
        for layer in self.layers:
            x = layer(x)
            features.append(x)
        return features


class ConvLstm(nn.Module):
    def __init__(self, channels, hidden):
        super().__init__()
        self.conv = nn.Conv2d(channels + hidden, 4 * hidden, 3, padding=1)

    def forward(self, x, h, c):
        i, f, o, g = torch.chunk(self.conv(torch.cat([x, h], 1)), 4, 1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * F.elu(g)
        h = torch.sigmoid(o) * F.elu(c)
        return h, c


class ConvBlock(nn.Module):
    def __init__(self, cin, cout, elu=True):
        super().__init__()
        self.conv, self.elu = nn.Conv2d(cin, cout, 3), elu

    def forward(self, x):
        y = self.conv(F.pad(x, (1, 1, 1, 1), mode="reflect"))
        return F.elu(y) if self.elu else y


class Decoder(nn.Module):
    def __init__(self, enc):
        super().__init__()
        self.up0, self.up1 = nn.ModuleDict(), nn.ModuleDict()
        for i in range(4, -1, -1):
            cin = enc[4] if i == 4 else DECODER_CHANNELS[i + 1]
            self.up0[str(i)] = ConvBlock(cin, DECODER_CHANNELS[i])
            self.up1[str(i)] = ConvBlock(DECODER_CHANNELS[i] + (enc[i - 1] if i > 0 else 0), DECODER_CHANNELS[i])
        self.heads = nn.ModuleList([ConvBlock(DECODER_CHANNELS[s], 1, elu=False) for s in range(4)])

    def forward(self, features):
        x, disparities = features[4], [None] * 4  # index = scale (0: full resolution)
        for i in range(4, -1, -1):
            x = F.interpolate(self.up0[str(i)](x), scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.up1[str(i)](x)
            if i < 4:
                disparities[i] = torch.sigmoid(self.heads[i](x))
        return disparities


class DepthNet(nn.Module):
    def __init__(self, recurrent, hidden):
        super().__init__()
        self.encoder = Encoder()
        enc = list(ENCODER_CHANNELS)
        self.lstm = ConvLstm(enc[4], hidden) if recurrent else None
        if recurrent:
            enc[4] = hidden
        self.decoder = Decoder(enc)

    def forward(self, image, state):
        features = self.encoder(image)
        if self.lstm is not None:
            h, c = self.lstm(features[4], *state)
            features[4], state = h, (h, c)
        return self.decoder(features), state


def to_depth(disparity, min_depth=0.1, max_depth=100.0):
    lo, hi = 1 / max_depth, 1 / min_depth
    return 1 / (lo + (hi - lo) * disparity)


class PoseNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder = Encoder()
        self.encoder.conv1 = nn.Conv2d(6, 64, 7, stride=2, padding=3, bias=False)
        self.squeeze = nn.Conv2d(512, 256, 1)
        self.pose0, self.pose1 = nn.Conv2d(256, 256, 3, padding=1), nn.Conv2d(256, 256, 3, padding=1)
        self.pose2 = nn.Conv2d(256, 6, 1)

    def forward(self, earlier, later):
        x = F.relu(self.squeeze(self.encoder(torch.cat([earlier, later], 1))[-1]))
        x = F.relu(self.pose1(F.relu(self.pose0(x))))
        out = 0.01 * self.pose2(x).mean((2, 3))
        return out[:, :3], out[:, 3:]


def transform(axis_angle, translation, invert):
    """4x4 rigid transforms from axis-angle and translation (Rodrigues)."""
    angle = axis_angle.norm(dim=1, keepdim=True).clamp_min(1e-7)
    axis = axis_angle / angle
    ca, sa = torch.cos(angle)[:, :, None], torch.sin(angle)[:, :, None]
    k = torch.zeros(axis.shape[0], 3, 3)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k = k - k.transpose(1, 2)
    eye = torch.eye(3).expand_as(k)
    r = eye + sa * k + (1 - ca) * (k @ k)
    t = translation[:, :, None]
    if invert:
        r = r.transpose(1, 2)
        t = -r @ t
    top = torch.cat([r, t], 2)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(r.shape[0], 1, 4)
    return torch.cat([top, bottom], 1)


def warp(source, depth, K, inv_K, target_to_source):
    b, _, h, w = depth.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)], 0).reshape(1, 3, -1).expand(b, 3, -1)
    cam = (inv_K[:, :3, :3] @ pix) * depth.reshape(b, 1, -1)
    cam = torch.cat([cam, torch.ones(b, 1, h * w)], 1)
    proj = (K @ target_to_source)[:, :3, :] @ cam
    uv = proj[:, :2] / (proj[:, 2:3] + 1e-7)
    grid = torch.stack([uv[:, 0] / (w - 1) * 2 - 1, uv[:, 1] / (h - 1) * 2 - 1], -1).reshape(b, h, w, 2)
    return F.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=True)


def ssim_dissimilarity(x, y):
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mx, my = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sx = F.avg_pool2d(x * x, 3, 1) - mx * mx
    sy = F.avg_pool2d(y * y, 3, 1) - my * my
    sxy = F.avg_pool2d(x * y, 3, 1) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    n = (2 * mx * my + c1) * (2 * sxy + c2)
    d = (mx * mx + my * my + c1) * (sx + sy + c2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def photometric(pred, target):
    return 0.85 * ssim_dissimilarity(pred, target).mean(1, True) + 0.15 * (target - pred).abs().mean(1, True)


def smoothness(disp, image):
    d = disp / (disp.mean((2, 3), True) + 1e-7)
    gx = (d[:, :, :, :-1] - d[:, :, :, 1:]).abs() * torch.exp(-(image[:, :, :, :-1] - image[:, :, :, 1:]).abs().mean(1, True))
    gy = (d[:, :, :-1] - d[:, :, 1:]).abs() * torch.exp(-(image[:, :, :-1] - image[:, :, 1:]).abs().mean(1, True))
    return gx.mean() + gy.mean()


def self_supervised_loss(disparities, target, sources, poses, K, inv_K):
    h, w = target.shape[2:]
    total = 0
    for scale, disp in enumerate(disparities):
        depth = to_depth(F.interpolate(disp, (h, w), mode="bilinear", align_corners=False))
        errors = [photometric(warp(s, depth, K, inv_K, p), target) for s, p in zip(sources, poses)]
        identity = [photometric(s, target) + torch.randn_like(target[:, :1]) * 1e-5 for s in sources]
        loss = torch.cat(identity + errors, 1).min(1)[0].mean()
        image = F.interpolate(target, disp.shape[2:], mode="bilinear", align_corners=False)
        total = total + loss + 1e-3 / (2 ** scale) * smoothness(disp, image)
    return total / len(disparities)


def train_bench(args):
    print(f"bench_peer --train: PyTorch {torch.__version__} eager, stage-2 step (self-supervised recurrent, "
          f"depth + pose nets, Adam), median of {args.steps} steps")
    print(f"{'size':8s} {'batch':>5s} {'threads':>7s} {'prec':5s} {'step ms':>10s} {'ms/sample':>10s}")
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        for size in args.sizes.split(","):
            paper = size == "paper"
            height, width, hidden = (192, 640, 512) if paper else (96, 320, 128)
            for batch, precision in [(int(b), p) for b in args.batches.split(",") for p in args.precisions.split(",")]:
                bf16 = precision == "bf16"
                torch.manual_seed(0)
                net, pose = DepthNet(True, hidden).train(), PoseNet().train()
                optimizer = torch.optim.Adam(list(net.parameters()) + list(pose.parameters()), lr=1e-4)
                image = torch.rand(batch, 3, height, width)
                prev, nxt = torch.rand_like(image), torch.rand_like(image)
                K = torch.tensor([[0.58 * width, 0, 0.5 * width, 0], [0, 1.92 * height, 0.5 * height, 0],
                                  [0, 0, 1, 0], [0, 0, 0, 1]]).expand(batch, 4, 4).contiguous()
                inv_K = torch.inverse(K)
                state = (torch.zeros(batch, hidden, height // 32, width // 32),) * 2
                times = []
                for step in range(3 + args.steps):
                    t = time.perf_counter()
                    optimizer.zero_grad()
                    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                        disparities, new_state = net(image, state)
                        poses = [transform(*pose(prev, image), invert=True), transform(*pose(image, nxt), invert=False)]
                    disparities = [d.float() for d in disparities]
                    poses = [m.float() for m in poses]
                    new_state = tuple(s.float() for s in new_state)
                    loss = self_supervised_loss(disparities, image, [prev, nxt], poses, K, inv_K)
                    loss.backward()
                    optimizer.step()
                    state = tuple(s.detach() for s in new_state)
                    if step >= 3:
                        times.append((time.perf_counter() - t) * 1e3)
                ms = statistics.median(times)
                print(f"{size:8s} {batch:5d} {threads:7d} {precision:5s} {ms:10.1f} {ms / batch:10.1f}", flush=True)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="paper,shipped")
    p.add_argument("--variants", default="recurrent,image")
    p.add_argument("--batches", default="1,8")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--precisions", default="fp32,bf16")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--train", action="store_true", help="time a stage-2 training step instead")
    args = p.parse_args()
    if args.train:
        return train_bench(args)
    print(f"bench_peer: PyTorch {torch.__version__} eager, median of {args.steps} steps")
    print(f"{'size':8s} {'variant':9s} {'batch':>5s} {'threads':>7s} {'prec':5s} {'step ms':>10s} {'ms/frame':>9s}")
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        for precision in args.precisions.split(","):
            for size in args.sizes.split(","):
                paper = size == "paper"
                height, width, hidden = (192, 640, 512) if paper else (96, 320, 128)
                for variant in args.variants.split(","):
                    torch.manual_seed(0)
                    net = DepthNet(variant == "recurrent", hidden).eval()
                    if precision == "bf16":
                        net = net.to(memory_format=torch.channels_last)
                    for batch in [int(b) for b in args.batches.split(",")]:
                        image = torch.rand(batch, 3, height, width)
                        if precision == "bf16":
                            image = image.contiguous(memory_format=torch.channels_last)
                        state = (torch.zeros(batch, hidden, height // 32, width // 32),) * 2
                        times = []
                        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
                            for step in range(3 + args.steps):
                                t = time.perf_counter()
                                disparities, new_state = net(image, state)
                                to_depth(disparities[0]).float()
                                if net.lstm is not None:
                                    state = new_state
                                if step >= 3:
                                    times.append((time.perf_counter() - t) * 1e3)
                        ms = statistics.median(times)
                        print(f"{size:8s} {variant:9s} {batch:5d} {threads:7d} {precision:5s} {ms:10.2f} {ms / batch:9.2f}",
                              flush=True)


if __name__ == "__main__":
    main()
