#!/usr/bin/env python3
"""The PyTorch peer of tools/depth_bench: the same network (ResNet-18 encoder with Monodepth2's input
normalisation, a ConvLSTM on the bottleneck with ELU activations, the Monodepth2-style decoder with
reflection padding, nearest upsampling and four sigmoid heads), timed with the same input sizes,
batches and thread counts, eager mode. Written for this project (not Monodepth2's code).

    LD_PRELOAD=/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4 /usr/bin/python3 scripts/bench_peer.py \
        [--sizes paper,shipped] [--variants recurrent,image] [--batches 1,8] [--threads 1,2] \
        [--precisions fp32,bf16] [--steps 20]

bf16 = torch.autocast("cpu", dtype=torch.bfloat16) with channels_last model and input (PyTorch's best
CPU setting here). Prints the same columns as depth_bench: the median step time of --steps after 3
warm-ups. Needs Debian's python3-torch and python3-torchvision (weights=None: nothing is downloaded).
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


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="paper,shipped")
    p.add_argument("--variants", default="recurrent,image")
    p.add_argument("--batches", default="1,8")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--precisions", default="fp32,bf16")
    p.add_argument("--steps", type=int, default=20)
    args = p.parse_args()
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
