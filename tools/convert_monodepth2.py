#!/usr/bin/python3
"""Converts Monodepth2 checkpoints and/or a torchvision ResNet-18 into a
clgraph safetensors file with the MonoIndoor++ parameter names.

  convert_monodepth2.py [--encoder encoder.pth] [--depth depth.pth]
      [--pose-encoder pose_encoder.pth] [--pose pose.pth]
      [--imagenet resnet18.pth] [--pose-channels 8|6 | --config C.json]
      [--coord-init zero|random] [--seed S] [--pose-residual-from-pose]
      --out weights.safetensors

Mapping (docs/weights.md has the full table):
  encoder.pth       encoder.*            -> encoder.*            (fc.* dropped)
  depth.pth         decoder.N.*          -> decoder.N.*
  pose_encoder.pth  encoder.*            -> pose_encoder.encoder.*
  pose.pth          net.N.*              -> pose.net.N.*  (and pose_residual.net.N.*
                                            with --pose-residual-from-pose)
  resnet18.pth      conv1.*, bn1.*, layerL.* -> encoder.* as is and
                    pose_encoder.encoder.* with conv1 built as below; fc.* dropped.
                    Files given explicitly take precedence over it.

Pose encoder conv1 (spec 1.3, 2.5), for the target input width C (8 with
coordinate channels, 6 without):
  3-channel kernel (ImageNet)      -> RGB part = kernel repeated x2 / 2
  6-channel kernel (Monodepth2)    -> kept as the RGB part
  C-channel kernel                 -> as is
  then, for C = 8, the two coordinate kernels are zeros (--coord-init zero,
  the default: the pretrained function is unchanged at step 0) or drawn
  N(0, sqrt(2 / fan_out)) like the rest of a fresh conv1 (--coord-init random).
Dropped: fc.*, num_batches_tracked, and Monodepth2's height/width/use_stereo
entries (kept as metadata). Every written tensor is checked against the
model's name and shape; anything unknown is an error.

The file's metadata "config" holds the model configuration its tensors make
(so that clgraph eval/infer need no --model): --config's when given, else
Monodepth2's (no scale network, no depth factorisation) with coordinate
channels where an 8-channel pose encoder is written, residual pose where
pose_residual is, and encoder.pth's training height and width.
"""

import argparse
import json
import math
import os
import sys

import numpy as np
import torch

# The tools run from a source tree: no __pycache__ next to them.
sys.dont_write_bytecode = True
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import safetensors_io  # noqa: E402
import torch_reference  # noqa: E402

MONODEPTH2_SCALARS = ("height", "width", "use_stereo")


class ConversionError(SystemExit):
    pass


def load_pth(path):
    try:
        sd = torch.load(path, map_location="cpu")
    except Exception as e:  # torch raises many types for a wrong file
        raise ConversionError(f"{path}: cannot be read as a PyTorch checkpoint: {e}") from None
    if hasattr(sd, "state_dict") and not isinstance(sd, dict):
        sd = sd.state_dict()  # a whole pickled module
    if not isinstance(sd, dict):
        raise ConversionError(f"{path}: expected a state_dict (a dict of tensors), got {type(sd).__name__}")
    tensors, scalars = {}, {}
    for k, v in sd.items():
        if torch.is_tensor(v):
            if not k.endswith("num_batches_tracked"):
                tensors[k] = v.detach().to(torch.float64).cpu()
        elif k in MONODEPTH2_SCALARS:
            scalars[k] = v
        else:
            raise ConversionError(f"{path}: entry '{k}' is a {type(v).__name__}, not a tensor")
    return tensors, scalars


def strip_prefix(tensors, prefix, path):
    out = {}
    for k, v in tensors.items():
        if not k.startswith(prefix):
            raise ConversionError(f"{path}: key '{k}' does not start with '{prefix}' (not a Monodepth2 file of this kind?)")
        out[k[len(prefix) :]] = v
    return out


def pose_conv1(w, channels, coord_init, gen, path):
    """The pose encoder's conv1 [64, channels, 7, 7] from a 3-, 6- or
    channels-wide kernel."""
    if w.dim() != 4 or w.shape[0] != 64 or tuple(w.shape[2:]) != (7, 7):
        raise ConversionError(f"{path}: conv1.weight has shape {list(w.shape)}, expected [64, C, 7, 7]")
    c = w.shape[1]
    if c == channels:
        return w
    if c == 3:
        rgb = torch.cat([w, w], 1) / 2.0
    elif c == 6:
        rgb = w
    else:
        raise ConversionError(
            f"{path}: conv1.weight has {c} input channels; the pose encoder takes {channels} "
            "(3-channel ImageNet and 6-channel Monodepth2 kernels can be converted)"
        )
    if channels == 6:
        return rgb
    if coord_init == "zero":
        coords = torch.zeros(64, channels - 6, 7, 7, dtype=w.dtype)
    else:
        std = math.sqrt(2.0 / (64 * 7 * 7))  # kaiming_normal_(mode="fan_out"), torchvision's conv init
        coords = torch.randn(64, channels - 6, 7, 7, generator=gen, dtype=torch.float64).to(w.dtype) * std
    return torch.cat([rgb, coords], 1)


def resnet_entries(tensors, path):
    """torchvision resnet18 keys without the classifier."""
    return {k: v for k, v in tensors.items() if not k.startswith("fc.")}


def model_config(args, out, scalars, channels):
    """The configuration of the model that the converted tensors make."""
    if args.config:
        return torch_reference.load_config(args.config)
    cfg = dict(torch_reference.DEFAULTS, **torch_reference.MONODEPTH2)
    cfg["coord_encoding"] = channels == 8 and any(k.startswith("pose_encoder.") for k in out)
    cfg["residual_pose"] = any(k.startswith("pose_residual.") for k in out)
    try:
        h, w = int(scalars["height"]), int(scalars["width"])
        if h > 0 and w > 0 and h % 32 == 0 and w % 32 == 0:
            cfg["height"], cfg["width"] = h, w
    except (KeyError, TypeError, ValueError):
        pass  # no (usable) recorded size: the default
    return cfg


def convert(args):
    channels = args.pose_channels
    if args.config:
        channels = 8 if torch_reference.load_config(args.config)["coord_encoding"] else 6
    gen = torch.Generator().manual_seed(args.seed)
    out, sources, meta, md2_scalars = {}, {}, {}, {}

    def put(name, value, origin):
        out[name] = value
        sources[name] = origin

    if args.imagenet:
        t, _ = load_pth(args.imagenet)
        if any(k.startswith("encoder.") for k in t):
            raise ConversionError(f"{args.imagenet}: looks like a Monodepth2 encoder file; pass it with --encoder")
        body = resnet_entries(t, args.imagenet)
        for k, v in body.items():
            put("encoder." + k, v, args.imagenet)
            if k == "conv1.weight":
                v = pose_conv1(v, channels, args.coord_init, gen, args.imagenet)
            put("pose_encoder.encoder." + k, v, args.imagenet)
    if args.encoder:
        t, md2_scalars = load_pth(args.encoder)
        meta.update({f"monodepth2_{k}": str(v) for k, v in md2_scalars.items()})
        for k, v in resnet_entries(strip_prefix(t, "encoder.", args.encoder), args.encoder).items():
            put("encoder." + k, v, args.encoder)
    if args.depth:
        t, _ = load_pth(args.depth)
        for k, v in strip_prefix(t, "decoder.", args.depth).items():
            put("decoder." + k, v, args.depth)
    if args.pose_encoder:
        t, _ = load_pth(args.pose_encoder)
        for k, v in resnet_entries(strip_prefix(t, "encoder.", args.pose_encoder), args.pose_encoder).items():
            if k == "conv1.weight":
                v = pose_conv1(v, channels, args.coord_init, gen, args.pose_encoder)
            put("pose_encoder.encoder." + k, v, args.pose_encoder)
    if args.pose:
        t, _ = load_pth(args.pose)
        for k, v in strip_prefix(t, "net.", args.pose).items():
            put("pose.net." + k, v, args.pose)
            if args.pose_residual_from_pose:
                put("pose_residual.net." + k, v, args.pose)
    if not out:
        raise ConversionError("nothing to convert: give at least one of --encoder, --depth, --pose-encoder, --pose, --imagenet")

    # Check against the model: the reference module has the C++ names.
    cfg = dict(
        torch_reference.DEFAULTS,
        coord_encoding=channels == 8,
        residual_pose=True,
        depth_factorization=False,
    )
    expected = {k: tuple(v.shape) for k, v in torch_reference.MonoIndoor(cfg).state_dict().items()}
    for name, v in out.items():
        if name not in expected:
            raise ConversionError(f"{sources[name]}: '{name}' is not a parameter of the model")
        if tuple(v.shape) != expected[name]:
            raise ConversionError(
                f"{sources[name]}: '{name}' has shape {list(v.shape)}, the model expects {list(expected[name])}"
            )
    # A module is converted whole or not at all: a half-filled encoder would
    # silently train from a mix of pretrained and random weights.
    for module in ("encoder.", "decoder.", "pose_encoder.", "pose.", "pose_residual."):
        given = [k for k in out if k.startswith(module)]
        if given:
            missing = [k for k in expected if k.startswith(module) and k not in out and not k.endswith("num_batches_tracked")]
            if missing:
                raise ConversionError(
                    f"{sources[given[0]]}: incomplete module '{module[:-1]}': missing {missing[:4]}"
                    + (f" and {len(missing) - 4} more" if len(missing) > 4 else "")
                )
    meta.update(
        {
            "converted_from": ";".join(sorted(set(sources.values()))),
            "pose_input_channels": str(channels),
            "coord_init": args.coord_init,
            "format": "clgraph-weights-1",
            "config": json.dumps({"model": model_config(args, out, md2_scalars, channels)}),
        }
    )
    safetensors_io.write(args.out, {k: v.numpy().astype(np.float32) for k, v in out.items()}, meta)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--encoder", help="Monodepth2 encoder.pth (depth encoder)")
    ap.add_argument("--depth", help="Monodepth2 depth.pth (depth decoder)")
    ap.add_argument("--pose-encoder", help="Monodepth2 pose_encoder.pth")
    ap.add_argument("--pose", help="Monodepth2 pose.pth (pose decoder)")
    ap.add_argument("--imagenet", help="torchvision resnet18 state_dict: initialises both encoders")
    ap.add_argument("--pose-channels", type=int, choices=[6, 8], default=8, help="pose encoder input width (8: coordinates)")
    ap.add_argument("--config", help="model configuration JSON: takes the pose input width from coord_encoding")
    ap.add_argument("--coord-init", choices=["zero", "random"], default="zero")
    ap.add_argument("--seed", type=int, default=0, help="seed of --coord-init random")
    ap.add_argument("--pose-residual-from-pose", action="store_true", help="also initialise pose_residual from pose.pth")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    torch.set_num_threads(2)
    out = convert(a)
    print(f"wrote {len(out)} tensors to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
