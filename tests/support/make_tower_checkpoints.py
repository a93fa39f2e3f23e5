#!/usr/bin/env python3
"""Writes random image-tower checkpoints for test_tower_convert (tools/convert_tower.py).

    python3 make_tower_checkpoints.py OUTDIR

Files (seeded torch.Generator; weights N(0, 1/fan_in), norms 1 + N(0, 0.1) / N(0, 0.05), the
rest N(0, 0.02..0.5)):
  timm.pt             bare timm SigLIP-style VisionTransformer + MAP head state dict (torch.save)
  timm_ref.safetensors    its tensors as F32 under the runtime names (visual.trunk.*)
  openclip.pt         full open_clip training checkpoint {'state_dict': {'module.' + CLIP keys,
                      visual.* and text-tower keys}, 'epoch', 'name'}; head_width 80 (2 heads)
  openclip_ref.safetensors
  openclip_f16.safetensors    the visual.* tensors (and logit_scale) as F16
  openclip_f16_ref.safetensors   their F16 values as F32
  bad_extra.pt        timm.pt plus 'head.weight'
  bad_missing.pt      openclip.pt without visual.ln_post.bias
  bad_top.pt          openclip.pt plus the top-level key 'foo'
"""
import collections
import json
import os
import sys

import numpy as np
import torch

out = sys.argv[1]
os.makedirs(out, exist_ok=True)
g = torch.Generator().manual_seed(20261213)


def rnd(name, shape):
    n = torch.randn(*shape, generator=g)
    if "norm" in name or "ln_" in name:
        return 1 + 0.1 * n if name.endswith("weight") else 0.05 * n
    if name.endswith("bias"):
        return 0.02 * n
    if name.endswith(("latent", "class_embedding")):
        return 0.5 * n
    if name.endswith(("pos_embed", "positional_embedding")):
        return 0.02 * n
    if name == "visual.proj":  # [W, F], used as x @ proj
        return n / shape[0] ** 0.5
    fan_in = int(np.prod(shape[1:])) if len(shape) > 1 else 1
    return n / fan_in ** 0.5


def block(prefix, names, d, m):
    return [(prefix + a, s) for a, s in [
        (names[0] + ".weight", [d]), (names[0] + ".bias", [d]),
        (names[1], [3 * d, d]), (names[2], [3 * d]),
        (names[3] + ".weight", [d, d]), (names[3] + ".bias", [d]),
        (names[4] + ".weight", [d]), (names[4] + ".bias", [d]),
        (names[5] + ".weight", [m, d]), (names[5] + ".bias", [m]),
        (names[6] + ".weight", [d, m]), (names[6] + ".bias", [d])]]


def make(specs):
    return collections.OrderedDict((k, rnd(k, s)) for k, s in specs)


def write_st(path, tensors, dtype="F32"):
    np_dt = {"F32": "<f4", "F16": "<f2"}[dtype]
    header, blobs, off = {}, [], 0
    for k, t in tensors.items():
        b = t.detach().numpy().astype(np_dt).tobytes()
        header[k] = {"dtype": dtype, "shape": list(t.shape), "data_offsets": [off, off + len(b)]}
        off += len(b)
        blobs.append(b)
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(len(h).to_bytes(8, "little"))
        f.write(h)
        for b in blobs:
            f.write(b)


# timm SigLIP-style: width 192 (3 heads of 64), 2 blocks, 64 px / patch 16, mlp 768.
d, m, L, p, T = 192, 768, 2, 16, 16
specs = [("patch_embed.proj.weight", [d, 3, p, p]), ("patch_embed.proj.bias", [d]),
         ("pos_embed", [1, T, d])]
for i in range(L):
    specs += block(f"blocks.{i}.", ["norm1", "attn.qkv.weight", "attn.qkv.bias", "attn.proj",
                                    "norm2", "mlp.fc1", "mlp.fc2"], d, m)
a = "attn_pool."
specs += [("norm.weight", [d]), ("norm.bias", [d]), (a + "latent", [1, 1, d]),
          (a + "q.weight", [d, d]), (a + "q.bias", [d]), (a + "kv.weight", [2 * d, d]),
          (a + "kv.bias", [2 * d]), (a + "proj.weight", [d, d]), (a + "proj.bias", [d]),
          (a + "norm.weight", [d]), (a + "norm.bias", [d]), (a + "mlp.fc1.weight", [m, d]),
          (a + "mlp.fc1.bias", [m]), (a + "mlp.fc2.weight", [d, m]), (a + "mlp.fc2.bias", [d])]
timm = make(specs)
torch.save(timm, os.path.join(out, "timm.pt"))
write_st(os.path.join(out, "timm_ref.safetensors"),
         {"visual.trunk." + k: v for k, v in timm.items()})
bad = collections.OrderedDict(timm)
bad["head.weight"] = torch.zeros(10, d)
torch.save(bad, os.path.join(out, "bad_extra.pt"))

# open_clip: width 160 (head_width 80: 2 heads), 2 blocks, 56 px / patch 14, mlp 640, embed 96.
d, m, L, p, T, F = 160, 640, 2, 14, 17, 96
specs = [("visual.class_embedding", [d]), ("visual.positional_embedding", [T, d]),
         ("visual.proj", [d, F]), ("visual.conv1.weight", [d, 3, p, p]),
         ("visual.ln_pre.weight", [d]), ("visual.ln_pre.bias", [d])]
for i in range(L):
    specs += block(f"visual.transformer.resblocks.{i}.",
                   ["ln_1", "attn.in_proj_weight", "attn.in_proj_bias", "attn.out_proj", "ln_2",
                    "mlp.c_fc", "mlp.c_proj"], d, m)
specs += [("visual.ln_post.weight", [d]), ("visual.ln_post.bias", [d])]
vis = make(specs)
text = collections.OrderedDict([
    ("positional_embedding", torch.randn(8, 64, generator=g)),
    ("text_projection", torch.randn(64, F, generator=g)),
    ("logit_scale", torch.tensor(4.6)),
    ("token_embedding.weight", torch.randn(50, 64, generator=g)),
    ("ln_final.weight", torch.ones(64)), ("ln_final.bias", torch.zeros(64)),
    ("transformer.resblocks.0.ln_1.weight", torch.ones(64))])
full = collections.OrderedDict((("module." + k), v) for k, v in list(vis.items()) + list(text.items()))
torch.save({"epoch": 3, "name": "random", "state_dict": full}, os.path.join(out, "openclip.pt"))
write_st(os.path.join(out, "openclip_ref.safetensors"), vis)
f16 = collections.OrderedDict(vis)
f16["logit_scale"] = torch.tensor(4.6)
write_st(os.path.join(out, "openclip_f16.safetensors"), f16, "F16")
write_st(os.path.join(out, "openclip_f16_ref.safetensors"),
         {k: v.half().float() for k, v in vis.items()})
missing = collections.OrderedDict(full)
del missing["module.visual.ln_post.bias"]
torch.save({"epoch": 3, "state_dict": missing}, os.path.join(out, "bad_missing.pt"))
torch.save({"epoch": 3, "state_dict": full, "foo": 1}, os.path.join(out, "bad_top.pt"))
