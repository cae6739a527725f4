"""Per-radar-frame CPU time of the CMR network with cached LiDAR features.

    scripts/env.sh python benchmarks/cmr_timing.py [--config small] [--threads 2] [--points 300] [--plane N]

Builds a synthetic 32 x 675 pair (LiDAR in a 135 deg FOV, M radar points), caches
``encode_lidar`` once and times ``forward_radar`` (batch 1, no grad). Prints parameter
counts and the median / p90 time per frame (and the LiDAR encoding time, once per node).
``--plane N`` adds N point-to-plane steps (``registration.cmr_plane``'s other settings; the
deployed default is 3), as the ``cmr`` method runs them.
"""

from __future__ import annotations

import math
import statistics
import time

import torch

from ltr2_cmr.cmr import build_model, load_cmr_config


def synthetic_pair(H: int, W: int, M: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    elev = torch.linspace(math.radians(15), math.radians(-25), H)
    az = math.pi - (torch.arange(W) + 0.5) * 2 * math.pi / W
    rng = 8 + 4 * torch.sin(3 * az)[None].expand(H, W) + torch.rand(H, W, generator=g)
    xyz = torch.stack([rng * torch.cos(elev[:, None]) * torch.cos(az), rng * torch.cos(elev[:, None]) * torch.sin(az),
                       rng * torch.sin(elev[:, None]).expand(H, W)])
    mask = ((az.abs() < math.radians(67.5))[None].expand(H, W) & (torch.rand(H, W, generator=g) > 0.1))[None]
    flat = torch.nonzero(mask.flatten()).squeeze(1)
    pick = flat[torch.randperm(len(flat), generator=g)[:M]]
    rp = xyz.reshape(3, -1)[:, pick].T + 0.05 * torch.randn(M, 3, generator=g)
    rmask = torch.zeros(1, H, W, dtype=torch.bool).flatten()
    rmask[pick] = True
    rmask = rmask.view(1, H, W)
    rgeo = torch.zeros(3, H * W)
    rgeo[:, pick] = rp.T
    b = {"lidar_geometry": xyz * mask, "lidar_intensity": torch.rand(1, H, W, generator=g) * mask, "lidar_mask": mask,
         "radar_geometry": rgeo.view(3, H, W), "radar_intensity": torch.rand(1, H, W, generator=g) * rmask,
         "radar_mask": rmask, "radar_doppler": torch.zeros(1, H, W), "radar_points": rp,
         "radar_point_values": torch.rand(M, generator=g), "radar_point_valid": torch.ones(M, dtype=torch.bool),
         "T_prior": torch.eye(4)}
    return {k: v[None] for k, v in b.items()}


def main() -> None:
    from ltr2_core.validate import OneLineParser, number

    ap = OneLineParser()
    ap.add_argument("--config", default="small")
    ap.add_argument("--threads", type=number(int, ge=1, le=1024), default=2)
    ap.add_argument("--points", type=number(int, ge=1, le=100_000), default=300)
    ap.add_argument("--iters", type=number(int, ge=1), default=30)
    ap.add_argument("--plane", type=number(int, ge=0, le=100), default=0, metavar="N",
                    help="point-to-plane steps after the network")
    args = ap.parse_args()
    plane = None
    if args.plane > 0:
        from ltr2_cmr.registration import load_registration_config

        plane = load_registration_config(overrides={"cmr_plane.iterations": args.plane}).cmr_plane
    torch.set_num_threads(args.threads)
    name, cfg, _ = load_cmr_config(args.config)
    model = build_model(cfg).eval()
    n_all = sum(p.numel() for p in model.parameters())
    groups: dict[str, int] = {}
    for n, p in model.named_parameters():
        groups[n.split(".")[0]] = groups.get(n.split(".")[0], 0) + p.numel()
    print(f"config {name}: {n_all} parameters; " + ", ".join(f"{k} {v}" for k, v in groups.items()))
    batch = synthetic_pair(*cfg.image_size, args.points)
    with torch.inference_mode():
        t0 = time.perf_counter()
        lf = model.encode_lidar(batch)
        t_lidar = time.perf_counter() - t0
        for _ in range(3):
            model.forward_radar(lf, batch, plane)
        times = []
        for _ in range(args.iters):
            t0 = time.perf_counter()
            model.forward_radar(lf, batch, plane)
            times.append(time.perf_counter() - t0)
    times.sort()
    print(f"threads {args.threads}, M {args.points}, plane steps {args.plane}: "
          f"forward_radar median {1e3 * statistics.median(times):.1f} ms, "
          f"p90 {1e3 * times[int(0.9 * len(times))]:.1f} ms; encode_lidar {1e3 * t_lidar:.1f} ms (once per node)")


if __name__ == "__main__":
    main()
