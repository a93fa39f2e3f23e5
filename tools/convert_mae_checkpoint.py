#!/usr/bin/env python3
"""facebookresearch-style MAE training checkpoint -> AnomNOVIC-RT MAE model directory.

    python3 tools/convert_mae_checkpoint.py checkpoint.pth --out models/mae
        [--enc-heads N] [--dec-heads N] [--layer-norm-eps E]
        [--input-mean R G B] [--input-std R G B]

Input: a torch pickle (torch.save) of {'model': state_dict, 'optimizer': ..., 'epoch': ...,
'args': ..., 'scaler': ...} as main_pretrain.py of facebookresearch/mae writes it (a bare state
dict is also accepted). Output: DIR/config.json (the schema of docs/runtime.md, read by
parse_mae_config) and DIR/model.safetensors (every tensor as F32, written here with numpy: u64
little-endian header length, JSON header padded with spaces to a multiple of 8 bytes, data).

Derived from the tensor shapes: patch_size and in_channels (patch_embed.proj.weight [We, Cin, p,
p]), image_size (pos_embed [1, 1 + (S/p)^2, We]), encoder / decoder widths and depths (blocks.{i},
decoder_blocks.{i}), mlp_ratio (mlp.fc1 rows / width; must be the same in encoder and decoder),
out_channels (decoder_pred rows / p^2). NOT derivable from shapes, hence flags: the head counts
(default width / 64 for the encoder and width / 32 for the decoder, which gives the paper
config's 12 and 16 for widths 768 and 512: pass the values the model was trained with),
layer_norm_eps (default 1e-6, MAE's partial(nn.LayerNorm, eps=1e-6)) and the input
normalisation (default ImageNet mean / std, as MAE's training transforms).

Refuses (message, exit code 1, nothing written) on: an unknown top-level key, an unknown or
missing state-dict key, a shape that does not fit the derived config, a non-floating tensor.
Both files are written to temporary names and renamed into place.
"""

import argparse
import json
import os
import re
import sys

import numpy as np

TOP_LEVEL_KEYS = {"model", "optimizer", "epoch", "args", "scaler"}
BLOCK_PARAMS = [
    ("norm1.weight", "w"), ("norm1.bias", "w"),
    ("attn.qkv.weight", "qkv_w"), ("attn.qkv.bias", "qkv_b"),
    ("attn.proj.weight", "ww"), ("attn.proj.bias", "w"),
    ("norm2.weight", "w"), ("norm2.bias", "w"),
    ("mlp.fc1.weight", "fc1_w"), ("mlp.fc1.bias", "fc1_b"),
    ("mlp.fc2.weight", "fc2_w"), ("mlp.fc2.bias", "w"),
]


class ConvertError(Exception):
    pass


def expected_specs(c):
    """Name -> shape, the same list as runtime mae_tensor_specs()."""
    d, dd, p = c["encoder"]["width"], c["decoder"]["width"], c["patch_size"]
    t = (c["image_size"] // p) ** 2 + 1
    s = {
        "cls_token": [1, 1, d],
        "pos_embed": [1, t, d],
        "patch_embed.proj.weight": [d, c["in_channels"], p, p],
        "patch_embed.proj.bias": [d],
    }

    def blocks(prefix, n, w):
        hidden = int(w * c["mlp_ratio"])
        shapes = {"w": [w], "ww": [w, w], "qkv_w": [3 * w, w], "qkv_b": [3 * w],
                  "fc1_w": [hidden, w], "fc1_b": [hidden], "fc2_w": [w, hidden]}
        for i in range(n):
            for name, kind in BLOCK_PARAMS:
                s[f"{prefix}.{i}.{name}"] = shapes[kind]

    blocks("blocks", c["encoder"]["depth"], d)
    s["norm.weight"], s["norm.bias"] = [d], [d]
    s["decoder_embed.weight"], s["decoder_embed.bias"] = [dd, d], [dd]
    s["mask_token"] = [1, 1, dd]
    s["decoder_pos_embed"] = [1, t, dd]
    blocks("decoder_blocks", c["decoder"]["depth"], dd)
    s["decoder_norm.weight"], s["decoder_norm.bias"] = [dd], [dd]
    s["decoder_pred.weight"] = [p * p * c["out_channels"], dd]
    s["decoder_pred.bias"] = [p * p * c["out_channels"]]
    return s


def shape_of(sd, name):
    if name not in sd:
        raise ConvertError(f"state dict: missing tensor '{name}' (needed to derive the config)")
    return list(sd[name].shape)


def count_blocks(sd, prefix):
    ids = set()
    for k in sd:
        m = re.match(rf"^{prefix}\.(\d+)\.", k)
        if m:
            ids.add(int(m.group(1)))
    n = len(ids)
    if ids != set(range(n)):
        raise ConvertError(f"state dict: {prefix}.{{i}} indices are not 0..{n - 1}: {sorted(ids)}")
    return n


def derive_config(sd, a):
    pw = shape_of(sd, "patch_embed.proj.weight")
    if len(pw) != 4 or pw[2] != pw[3]:
        raise ConvertError(f"patch_embed.proj.weight: expected [We, Cin, p, p], got {pw}")
    enc_w, in_ch, p = pw[0], pw[1], pw[2]
    pos = shape_of(sd, "pos_embed")
    grid = int(round((pos[1] - 1) ** 0.5)) if len(pos) == 3 and pos[1] > 1 else 0
    if len(pos) != 3 or grid * grid != pos[1] - 1:
        raise ConvertError(f"pos_embed: expected [1, 1 + g*g, We], got {pos}")
    dec_w = shape_of(sd, "decoder_embed.weight")[0]
    enc_depth, dec_depth = count_blocks(sd, "blocks"), count_blocks(sd, "decoder_blocks")
    if enc_depth == 0 or dec_depth == 0:
        raise ConvertError(f"state dict: {enc_depth} encoder and {dec_depth} decoder blocks")
    enc_hidden = shape_of(sd, "blocks.0.mlp.fc1.weight")[0]
    dec_hidden = shape_of(sd, "decoder_blocks.0.mlp.fc1.weight")[0]
    if enc_hidden * dec_w != dec_hidden * enc_w:
        raise ConvertError(
            f"mlp_ratio differs: encoder {enc_hidden}/{enc_w}, decoder {dec_hidden}/{dec_w} "
            "(config.json has one mlp_ratio)")
    pred = shape_of(sd, "decoder_pred.weight")[0]
    if pred % (p * p) != 0:
        raise ConvertError(f"decoder_pred.weight: {pred} rows is not a multiple of p*p = {p * p}")
    enc_heads = a.enc_heads if a.enc_heads else max(1, enc_w // 64)
    dec_heads = a.dec_heads if a.dec_heads else max(1, dec_w // 32)
    for what, w, h in (("encoder", enc_w, enc_heads), ("decoder", dec_w, dec_heads)):
        if w % h != 0:
            raise ConvertError(f"{what}: width {w} is not divisible by {h} heads")
    return {
        "architecture": "mae_vit",
        "image_size": grid * p, "patch_size": p, "in_channels": in_ch,
        "out_channels": pred // (p * p),
        "encoder": {"width": enc_w, "depth": enc_depth, "heads": enc_heads},
        "decoder": {"width": dec_w, "depth": dec_depth, "heads": dec_heads},
        "mlp_ratio": enc_hidden / enc_w,
        "layer_norm_eps": a.layer_norm_eps,
        "input_mean": list(a.input_mean),
        "input_std": list(a.input_std),
    }


def to_numpy_f32(name, t):
    import torch
    if not isinstance(t, torch.Tensor):
        raise ConvertError(f"state dict: '{name}' is a {type(t).__name__}, not a tensor")
    if not t.is_floating_point():
        raise ConvertError(f"state dict: '{name}' has dtype {t.dtype}, expected a float type")
    return t.detach().to(torch.float32).contiguous().cpu().numpy()


def safetensors_bytes(tensors):
    """tensors: list of (name, float32 ndarray) -> header + data as bytes pieces."""
    header, offset = {}, 0
    for name, arr in tensors:
        n = arr.nbytes
        header[name] = {"dtype": "F32", "shape": list(arr.shape), "data_offsets": [offset, offset + n]}
        offset += n
    h = json.dumps(header, separators=(",", ":")).encode("utf-8")
    h += b" " * ((8 - len(h) % 8) % 8)
    return [np.uint64(len(h)).astype("<u8").tobytes(), h] + [
        arr.astype("<f4", copy=False).tobytes() for _, arr in tensors]


def write_atomic(path, pieces):
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        for piece in pieces:
            f.write(piece)
    return tmp


def convert(a):
    import torch
    try:
        ckpt = torch.load(a.checkpoint, map_location="cpu")
    except Exception as e:  # noqa: BLE001 (any unpickling error is reported with the file)
        raise ConvertError(f"{a.checkpoint}: cannot load as a torch checkpoint: {e}") from e
    if not isinstance(ckpt, dict):
        raise ConvertError(f"{a.checkpoint}: expected a dict, got {type(ckpt).__name__}")
    if "model" in ckpt and isinstance(ckpt["model"], dict):
        unknown = sorted(str(k) for k in ckpt if k not in TOP_LEVEL_KEYS)
        if unknown:
            raise ConvertError(f"{a.checkpoint}: unknown top-level keys {unknown} "
                               f"(known: {sorted(TOP_LEVEL_KEYS)})")
        sd = ckpt["model"]
    else:
        sd = ckpt  # a bare state dict
    config = derive_config(sd, a)
    specs = expected_specs(config)
    unknown = sorted(str(k) for k in sd if k not in specs)
    if unknown:
        raise ConvertError(f"{a.checkpoint}: unrecognised state-dict keys {unknown[:10]}"
                           + (f" (+{len(unknown) - 10} more)" if len(unknown) > 10 else ""))
    tensors = []
    for name, shape in specs.items():
        if name not in sd:
            raise ConvertError(f"{a.checkpoint}: missing tensor '{name}' (shape {shape})")
        arr = to_numpy_f32(name, sd[name])
        if list(arr.shape) != shape:
            raise ConvertError(f"{a.checkpoint}: tensor '{name}': expected shape {shape}, "
                               f"got {list(arr.shape)}")
        tensors.append((name, arr))
    os.makedirs(a.out, exist_ok=True)
    st_path, cfg_path = os.path.join(a.out, "model.safetensors"), os.path.join(a.out, "config.json")
    tmp_st = write_atomic(st_path, safetensors_bytes(tensors))
    tmp_cfg = write_atomic(cfg_path, [(json.dumps(config, indent=2) + "\n").encode()])
    os.replace(tmp_st, st_path)
    os.replace(tmp_cfg, cfg_path)
    return config


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--out", required=True, help="model directory to write")
    p.add_argument("--enc-heads", type=int, default=0, help="default: encoder width / 64")
    p.add_argument("--dec-heads", type=int, default=0, help="default: decoder width / 32")
    p.add_argument("--layer-norm-eps", type=float, default=1e-6)
    p.add_argument("--input-mean", type=float, nargs=3, default=[0.485, 0.456, 0.406])
    p.add_argument("--input-std", type=float, nargs=3, default=[0.229, 0.224, 0.225])
    a = p.parse_args(argv)
    try:
        c = convert(a)
    except ConvertError as e:
        print(f"convert_mae_checkpoint: {e}", file=sys.stderr)
        return 1
    print(f"wrote {a.out}: image {c['image_size']}, patch {c['patch_size']}, "
          f"encoder {c['encoder']}, decoder {c['decoder']}, out_channels {c['out_channels']} "
          "(heads from flags/defaults, not from the checkpoint)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
