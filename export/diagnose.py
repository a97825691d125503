"""Is the corner regression learning, or collapsed on the object centre?

    python -m export.diagnose runs/flight/ckpt.pt [--split validation] [--every 10]

For the most confident cell of each image of a cached split, compares the predicted corners with the
true ones: the spread ratio (predicted / true extent; ~0 when every corner sits on the centre) and
the mean corner error next to the error of the collapsed prediction (every corner at the true
centroid). A network that has learned attitude has a spread ratio near 1 and an error well below the
collapsed one; one that memorises its training sequences shows that on `training` only.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from export.data import CachedSplit, build_cache, load_objects
from export.network import normalize_bgr_uint8
from export.onnx_export import load_checkpoint
from export.train import best_cell_corner_errors
from flightpose.core.camera import project


def corner_diagnosis(net, cfg, split: CachedSplit, keypoints: np.ndarray, diameter: float, every: int = 10):
    rows = []
    with torch.no_grad():
        for i in range(0, len(split), every):
            image = torch.from_numpy(np.array(split.images[i]))[None]
            decoded = net.decode_all(net(normalize_bgr_uint8(image)), cfg.input_size)
            logits = torch.cat([lg for lg, _ in decoded], 1)[0, :, 0].numpy()
            corners = torch.cat([c for _, c in decoded], 1)[0, :, 0].numpy()
            true = project(keypoints, split.R[i, 0], split.t[i, 0], split.K_int)
            rows.append((split.t[i, 0, 2] / diameter, *best_cell_corner_errors(logits, corners, true)))
    return np.array(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.diagnose", description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", help="training checkpoint (OUT/ckpt.pt)")
    ap.add_argument("--split", default="validation", help="split of the training data (default: %(default)s)")
    ap.add_argument(
        "--every", type=int, default=10, help="every N-th image of the split (default: %(default)s)"
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    net, cfg, _ = load_checkpoint(args.checkpoint)
    split = CachedSplit(build_cache(cfg.data, args.split, cfg.input_size, cfg.K_int(), cfg.cache_dir))
    obj = load_objects(cfg.data, split.meta["obj_ids"], cfg.keypoint_scale)[0]
    rows = corner_diagnosis(net, cfg, split, obj.keypoints, obj.diameter, args.every)
    print(f"{args.checkpoint}: {args.split}, {len(rows)} images")
    for lo, hi in ((1, 4), (4, 7), (7, 10.5)):
        m = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
        if m.any():
            print(
                f"  {lo:g}-{hi:g} d ({m.sum():3d}): spread ratio {rows[m, 1].mean():.2f}, corner error "
                f"{rows[m, 2].mean():.1f} px vs {rows[m, 3].mean():.1f} px collapsed"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
