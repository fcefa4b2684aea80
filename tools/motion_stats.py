#!/usr/bin/env python3
"""How far the camera moves between a training sample's frames, and how much
of the photometric error the pose alone and the depth can explain.

For pairs (t, t + stride) of a dataset with ground-truth depth and poses, at
the training resolution, it prints the mean image motion in pixels, the
rotation in degrees, the translation against the median depth, and the mean
L1 colour error of four warps of the source into the target:

  identity          no warp (what a pose network starting at zero motion sees)
  gt depth + pose   the ground truth: the floor a perfect network reaches
  flat depth + pose the ground-truth pose over a constant depth (the median):
                    what the pose alone can explain, before depth is learnt
  flat + rotation   the same without translation

A pose network trained from scratch has to find the motion from the
photometric gradient at zero motion, which reaches only as far as the image
is smooth: the further the pixels move, the less that gradient says.

Layouts: dvmvs (K.txt, poses.txt, images/, depth/ in mm) and 7scenes
(frame-NNNNNN.color.jpg/.depth.png/.pose.txt, camera-intrinsics.txt).
Needs numpy and Pillow (Debian: python3-numpy, python3-pil).

Usage: tools/motion_stats.py DATASET [--stride N] [--height 128 --width 160] [--pairs 25] [--json]
"""
import argparse
import glob
import json
import os
import sys

import numpy as np
from PIL import Image


def open_dataset(root):
    if os.path.exists(os.path.join(root, "K.txt")):
        names = sorted(os.listdir(os.path.join(root, "images")))
        poses = np.loadtxt(os.path.join(root, "poses.txt")).reshape(-1, 4, 4)
        images = [os.path.join(root, "images", n) for n in names]
        depths = [os.path.join(root, "depth", n) for n in names]
        return np.loadtxt(os.path.join(root, "K.txt")), images, depths, list(poses)
    if os.path.exists(os.path.join(root, "camera-intrinsics.txt")):
        images = sorted(glob.glob(os.path.join(root, "frame-*.color.*")))
        stems = [p.split(".color.")[0] for p in images]
        poses = [np.loadtxt(s + ".pose.txt").reshape(4, 4) for s in stems]
        return np.loadtxt(os.path.join(root, "camera-intrinsics.txt")), images, [s + ".depth.png" for s in stems], poses
    sys.exit(f"motion_stats.py: {root}: neither a dvmvs folder (K.txt) nor a 7-Scenes one (camera-intrinsics.txt)")


def load_rgb(path, size):
    im = Image.open(path).convert("RGB")
    return np.asarray(im.resize(size, Image.BOX), np.float32) / 255.0, im.size


def load_depth(path, size):
    d = np.asarray(Image.open(path), np.float32)
    d[d >= 65535] = 0
    return np.asarray(Image.fromarray(d / 1000.0).resize(size, Image.NEAREST), np.float32)


def bilinear(img, u, v):
    h, w = img.shape[:2]
    x0, y0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    ok = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    x0, y0 = np.clip(x0, 0, w - 2), np.clip(y0, 0, h - 2)
    out = (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy) + img[y0 + 1, x0] * (1 - fx) * fy
           + img[y0 + 1, x0 + 1] * fx * fy)
    return out, ok


def pair_stats(K, target, source, depth, T):
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    valid = depth.ravel() > 0
    median = float(np.median(depth.ravel()[valid]))
    tgt = target.reshape(-1, 3)

    def project(d, transform):
        X = np.linalg.inv(K) @ pix * d
        Xs = transform[:3, :3] @ X + transform[:3, 3:4]
        return Xs[0] / Xs[2], Xs[1] / Xs[2], Xs[2] > 0

    def error(d, transform, mask):
        us, vs, front = project(d, transform)
        p = K @ np.stack([us, vs, np.ones_like(us)])
        warped, inside = bilinear(source, p[0], p[1])
        keep = mask & inside & front
        return float(np.abs(warped[keep] - tgt[keep]).mean()), p[0], p[1], keep

    rotation = T.copy()
    rotation[:3, 3] = 0
    gt, pu, pv, keep = error(depth.ravel(), T, valid)
    flow = float(np.hypot(pu - pix[0], pv - pix[1])[keep].mean())
    return {
        "flow_px": flow,
        "rotation_deg": float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))),
        "translation_over_depth": float(np.linalg.norm(T[:3, 3]) / median),
        "identity": float(np.abs(source.reshape(-1, 3)[valid] - tgt[valid]).mean()),
        "gt_depth_pose": gt,
        "flat_depth_pose": error(median, T, np.ones_like(valid))[0],
        "flat_rotation": error(median, rotation, np.ones_like(valid))[0],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--stride", type=int, default=1, help="frames between target and source (train --frame-stride)")
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--pairs", type=int, default=25, help="pairs spread evenly over the sequence")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    if a.stride < 1 or a.pairs < 1 or a.height < 8 or a.width < 8:
        sys.exit("motion_stats.py: --stride and --pairs must be >= 1, --height and --width >= 8")
    K0, images, depths, poses = open_dataset(a.dataset)
    if len(images) <= a.stride:
        sys.exit(f"motion_stats.py: {a.dataset} has {len(images)} frames, too few for --stride {a.stride}")
    size = (a.width, a.height)
    rows = []
    for t in np.linspace(0, len(images) - 1 - a.stride, min(a.pairs, len(images) - a.stride)).astype(int):
        target, (w0, h0) = load_rgb(images[t], size)
        source, _ = load_rgb(images[t + a.stride], size)
        K = K0.copy()
        K[0] *= a.width / w0
        K[1] *= a.height / h0
        T = np.linalg.inv(poses[t + a.stride]) @ poses[t]  # target camera -> source camera (poses: camera to world)
        rows.append(pair_stats(K, target, source, load_depth(depths[t], size), T))
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    worst = {k: float(np.max([r[k] for r in rows])) for k in ("flow_px", "rotation_deg")}
    if a.json:
        print(json.dumps({"dataset": a.dataset, "stride": a.stride, "size": [a.height, a.width], "pairs": len(rows),
                          "mean": mean, "max": worst}, indent=1))
        return
    print(f"{a.dataset}, stride {a.stride}, {a.height}x{a.width}, {len(rows)} pairs")
    print(f"  motion: {mean['flow_px']:.1f} px (at most {worst['flow_px']:.1f}), {mean['rotation_deg']:.2f} deg "
          f"(at most {worst['rotation_deg']:.2f}), translation {100 * mean['translation_over_depth']:.1f}% of the median depth")
    print(f"  L1 colour error: identity {mean['identity']:.4f}, gt depth + pose {mean['gt_depth_pose']:.4f}, "
          f"flat depth + pose {mean['flat_depth_pose']:.4f}, flat + rotation only {mean['flat_rotation']:.4f}")


if __name__ == "__main__":
    main()
