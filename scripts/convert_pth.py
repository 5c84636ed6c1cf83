#!/usr/bin/env python3
"""Convert an official PointMBF / UR&R checkpoint (.pth / .pkl saved by torch) to safetensors
with the reference's state_dict names, for `mbf-pipe eval --method pointmbf --checkpoint`.

Usage: python3 scripts/convert_pth.py CHECKPOINT.pkl OUT.safetensors

Needs torch and safetensors (pip install torch safetensors). The checkpoint may be a bare
state_dict or a dict holding one under "model" / "state_dict"; DataParallel's "module."
prefix is removed. Every tensor is written contiguous; floating ones as float32. The
checkpoint's cfg name (ScanNet or 3DMatch), when present, goes into the metadata because
the reference's test.py picks voxelisation and neighbour limits from it.
"""
import sys


def state_dict_of(ckpt):
    if isinstance(ckpt, dict):
        for key in ("model", "state_dict", "model_state_dict"):
            if key in ckpt and isinstance(ckpt[key], dict):
                return ckpt[key]
    return ckpt


def cfg_name(ckpt):
    cfg = ckpt.get("cfg") if isinstance(ckpt, dict) else None
    for path in (("name",), ("DATASET", "name"), ("dataset", "name")):
        node = cfg
        for part in path:
            node = getattr(node, part, None) if not isinstance(node, dict) else node.get(part)
        if isinstance(node, str):
            return node
    return None


def main(argv):
    if len(argv) != 3:
        sys.exit(__doc__)
    import torch
    from safetensors.torch import save_file

    ckpt = torch.load(argv[1], map_location="cpu", weights_only=False)
    sd = state_dict_of(ckpt)
    if not isinstance(sd, dict) or not sd:
        sys.exit(f"{argv[1]}: no state_dict found (keys: {list(ckpt)[:10] if isinstance(ckpt, dict) else type(ckpt)})")
    out = {}
    for name, t in sd.items():
        if not torch.is_tensor(t):
            continue
        name = name[len("module."):] if name.startswith("module.") else name
        t = t.detach().cpu().contiguous()
        out[name] = t.float() if t.is_floating_point() else t
    missing = [k for k in ("map.map.weight", "cnn_pre_stages.0.conv.weight", "pcd_pre_stages.0.KPConv.kernel_points") if k not in out]
    if missing:
        print(f"warning: {argv[1]} lacks {missing}: not a full PointMBF checkpoint?", file=sys.stderr)
    meta = {"source": argv[1]}
    name = cfg_name(ckpt)
    if name:
        meta["reference_cfg_name"] = name
    save_file(out, argv[2], metadata=meta)
    print(f"{argv[2]}: {len(out)} tensors" + (f" (cfg name {name})" if name else ""))


if __name__ == "__main__":
    main(sys.argv)
