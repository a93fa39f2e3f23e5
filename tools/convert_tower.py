#!/usr/bin/env python3
"""open_clip / timm image-tower weights -> AnomNOVIC-RT CLIP tower directory (docs/clip_tower.md).

    python3 tools/convert_tower.py WEIGHTS --out DIR [--act gelu|quick_gelu] [--head-width N]
        [--mean R G B] [--std R G B] [--trust-pickle]

WEIGHTS is one of
  - an open_clip CLIP state dict (`visual.*` plus text-tower keys), or just the visual tower's
    state dict (`conv1.weight`, ...: the `visual.` prefix is added);
  - an open_clip TimmModel SigLIP tower (`visual.trunk.*`, NOVIC ta4's ViT-B-16-SigLIP) or a
    bare timm VisionTransformer state dict with the MAP head (`patch_embed.proj.weight`, ...,
    `attn_pool.*`: the `visual.trunk.` prefix is added);
  - a full open_clip training checkpoint: {'state_dict': ..., 'epoch', 'name', 'optimizer',
    'scaler'} (a DDP `module.` prefix on every key is removed);
as a torch.save file (.pt/.pth/.bin; read with a restricted unpickler that allows only tensors,
storages, dtypes and OrderedDict; --trust-pickle uses torch.load for other pickles from a trusted
source) or a .safetensors file (F32/F16/BF16).

Output: DIR/config.json (schema of docs/clip_tower.md, read by parse_clip_tower_config) and
DIR/visual.safetensors (every tower tensor as F32 under the runtime's names). Derived from the
tensor shapes: patch size and width (patch conv weight [W, 3, p, p]), image size (positional
table: open_clip [1 + g*g, W], timm [1, g*g, W]), layers (block indices), mlp ratio (first fc
rows / W), embed_dim (open_clip `visual.proj` [W, F]; timm MAP: W). NOT derivable from shapes,
hence flags: the head width (default: 80 for W = 1280 (ViT-H), 88 for 1408, 104 for 1664, else
64, as open_clip's model configs have it), open_clip's activation --act (required for open_clip
towers: quick_gelu for OpenAI / DFN / MetaCLIP weights, gelu for LAION / DataComp; timm towers use
exact GELU, and --act quick_gelu is refused), mean / std (default OpenAI CLIP for open_clip,
0.5 for SigLIP). LayerNorm eps is the architecture's (open_clip 1e-5, timm SigLIP 1e-6).

Refused (message naming the key, exit code 1, nothing written): an unknown top-level key, a
tensor that is neither a tower tensor of the recognised layout nor a known text-tower tensor
(open_clip CLIP: token_embedding, positional_embedding, transformer.*, ln_final, text_projection,
logit_scale, logit_bias, attn_mask; CustomTextCLIP: text.*; these are skipped and counted), a
missing tensor, a shape that does not fit the derived config, a non-floating tensor. Files are
written in a temporary directory inside DIR's parent and moved into place at the end.
"""

import argparse
import json
import os
import re
import shutil
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from convert_novic_checkpoint import ConvertError, load_zip_checkpoint  # noqa: E402

import numpy as np  # noqa: E402

TOP_LEVEL_KEYS = {"state_dict", "epoch", "name", "optimizer", "scaler"}
TEXT_EXACT = {"token_embedding.weight", "positional_embedding", "ln_final.weight", "ln_final.bias",
              "text_projection", "logit_scale", "logit_bias", "attn_mask"}
TEXT_PREFIXES = ("transformer.", "text.")
OPENAI_MEAN = [0.48145466, 0.4578275, 0.40821073]
OPENAI_STD = [0.26862954, 0.26130258, 0.27577711]
HEAD_WIDTH_BY_WIDTH = {1152: 72, 1280: 80, 1408: 88, 1664: 104}  # 1152: SigLIP SO400M (yb3)
TRUNK = "visual.trunk."


def is_text_key(k):
    return k in TEXT_EXACT or k.startswith(TEXT_PREFIXES)


def open_clip_specs(c):
    """Name -> shape, the same list as runtime clip_tower_tensor_specs() (open_clip)."""
    d, p, m = c["width"], c["patch_size"], c["mlp"]
    t = (c["image_size"] // p) ** 2 + 1
    s = {"visual.class_embedding": [d], "visual.positional_embedding": [t, d],
         "visual.proj": [d, c["embed_dim"]], "visual.conv1.weight": [d, 3, p, p],
         "visual.ln_pre.weight": [d], "visual.ln_pre.bias": [d]}
    for i in range(c["layers"]):
        b = f"visual.transformer.resblocks.{i}."
        s.update({b + "ln_1.weight": [d], b + "ln_1.bias": [d],
                  b + "attn.in_proj_weight": [3 * d, d], b + "attn.in_proj_bias": [3 * d],
                  b + "attn.out_proj.weight": [d, d], b + "attn.out_proj.bias": [d],
                  b + "ln_2.weight": [d], b + "ln_2.bias": [d],
                  b + "mlp.c_fc.weight": [m, d], b + "mlp.c_fc.bias": [m],
                  b + "mlp.c_proj.weight": [d, m], b + "mlp.c_proj.bias": [d]})
    s["visual.ln_post.weight"], s["visual.ln_post.bias"] = [d], [d]
    return s


def timm_specs(c):
    """Name -> shape, the same list as runtime clip_tower_tensor_specs() (timm MAP)."""
    d, p, m = c["width"], c["patch_size"], c["mlp"]
    t = (c["image_size"] // p) ** 2
    s = {TRUNK + "pos_embed": [1, t, d], TRUNK + "patch_embed.proj.weight": [d, 3, p, p],
         TRUNK + "patch_embed.proj.bias": [d]}
    for i in range(c["layers"]):
        b = f"{TRUNK}blocks.{i}."
        s.update({b + "norm1.weight": [d], b + "norm1.bias": [d],
                  b + "attn.qkv.weight": [3 * d, d], b + "attn.qkv.bias": [3 * d],
                  b + "attn.proj.weight": [d, d], b + "attn.proj.bias": [d],
                  b + "norm2.weight": [d], b + "norm2.bias": [d],
                  b + "mlp.fc1.weight": [m, d], b + "mlp.fc1.bias": [m],
                  b + "mlp.fc2.weight": [d, m], b + "mlp.fc2.bias": [d]})
    a = TRUNK + "attn_pool."
    s.update({TRUNK + "norm.weight": [d], TRUNK + "norm.bias": [d], a + "latent": [1, 1, d],
              a + "q.weight": [d, d], a + "q.bias": [d], a + "kv.weight": [2 * d, d],
              a + "kv.bias": [2 * d], a + "proj.weight": [d, d], a + "proj.bias": [d],
              a + "norm.weight": [d], a + "norm.bias": [d], a + "mlp.fc1.weight": [m, d],
              a + "mlp.fc1.bias": [m], a + "mlp.fc2.weight": [d, m], a + "mlp.fc2.bias": [d]})
    return s


# ---- reading ----------------------------------------------------------------------------------

SAFETENSORS_NP = {"F32": "<f4", "F16": "<f2", "F64": "<f8", "BF16": "<u2", "I64": "<i8",
                  "I32": "<i4", "I16": "<i2", "I8": "i1", "U8": "u1", "BOOL": "?"}


def read_safetensors(path):
    """-> {name: float32 ndarray}; non-float dtypes raise when the tensor is used."""
    with open(path, "rb") as f:
        raw = f.read()
    if len(raw) < 8:
        raise ConvertError(f"{path}: not a safetensors file (shorter than 8 bytes)")
    n = int.from_bytes(raw[:8], "little")
    if n > len(raw) - 8:
        raise ConvertError(f"{path}: header length {n} exceeds the file size")
    try:
        header = json.loads(raw[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConvertError(f"{path}: bad safetensors header: {e}") from e
    base, out = 8 + n, {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dt = info.get("dtype")
        if dt not in SAFETENSORS_NP:
            raise ConvertError(f"{path}: tensor '{name}': unknown dtype {dt!r}")
        b, e = info["data_offsets"]
        arr = np.frombuffer(raw[base + b:base + e], dtype=SAFETENSORS_NP[dt])
        if dt == "BF16":
            arr = (arr.astype(np.uint32) << 16).view(np.float32)
        elif dt not in ("F32", "F16", "F64"):
            out[name] = ("non-float", dt)
            continue
        out[name] = arr.astype(np.float32).reshape(info["shape"])
    return out


def to_f32(name, t):
    if isinstance(t, np.ndarray):
        return t
    if isinstance(t, tuple) and t and t[0] == "non-float":
        raise ConvertError(f"tensor '{name}' has dtype {t[1]}, expected a float type")
    import torch
    if not isinstance(t, torch.Tensor):
        raise ConvertError(f"'{name}' is a {type(t).__name__}, not a tensor")
    if not t.is_floating_point():
        raise ConvertError(f"tensor '{name}' has dtype {t.dtype}, expected a float type")
    return t.detach().to(torch.float32).contiguous().cpu().numpy()


def load_state_dict(path, trust):
    if not os.path.isfile(path):
        raise ConvertError(f"{path}: no such file")
    if path.endswith(".safetensors"):
        return read_safetensors(path), "safetensors"
    if trust:
        import torch
        try:
            obj = torch.load(path, map_location="cpu")
        except Exception as e:  # noqa: BLE001
            raise ConvertError(f"{path}: cannot load as a torch checkpoint: {e}") from e
    else:
        obj = load_zip_checkpoint(path)
    if not isinstance(obj, dict):
        raise ConvertError(f"{path}: expected a dict, got {type(obj).__name__}")
    kind = "torch state dict"
    if "state_dict" in obj and isinstance(obj["state_dict"], dict):
        unknown = sorted(str(k) for k in obj if k not in TOP_LEVEL_KEYS)
        if unknown:
            raise ConvertError(f"{path}: unknown top-level keys {unknown} "
                               f"(known: {sorted(TOP_LEVEL_KEYS)})")
        obj, kind = obj["state_dict"], "open_clip checkpoint"
    for k in obj:
        if not isinstance(k, str):
            raise ConvertError(f"{path}: state-dict key {k!r} is not a string")
    if obj and all(k.startswith("module.") for k in obj):
        obj = {k[len("module."):]: v for k, v in obj.items()}
    return dict(obj), kind


# ---- layout and config --------------------------------------------------------------------------

def normalise_names(sd, path):
    """Adds the visual. / visual.trunk. prefix to bare tower state dicts; -> (sd, arch, prefix
    added)."""
    if "patch_embed.proj.weight" in sd or "attn_pool.latent" in sd:
        return {TRUNK + k: v for k, v in sd.items()}, "timm", TRUNK
    if "conv1.weight" in sd or "class_embedding" in sd:
        return {"visual." + k: v for k, v in sd.items()}, "open_clip", "visual."
    if any(k.startswith(TRUNK) for k in sd):
        return sd, "timm", ""
    if any(k.startswith("visual.") for k in sd):
        return sd, "open_clip", ""
    raise ConvertError(f"{path}: no image tower recognised (no visual.*, conv1.weight or "
                       f"patch_embed.proj.weight key; first keys: {sorted(sd)[:5]})")


def shape_of(sd, name, path):
    if name not in sd:
        raise ConvertError(f"{path}: missing tensor '{name}' (needed to derive the config)")
    return list(sd[name].shape)


def count_blocks(sd, prefix, path):
    ids = {int(m.group(1)) for k in sd for m in [re.match(rf"^{re.escape(prefix)}(\d+)\.", k)] if m}
    if not ids or ids != set(range(len(ids))):
        raise ConvertError(f"{path}: {prefix}{{i}} indices are not 0..n-1: {sorted(ids)}")
    return len(ids)


def derive(sd, arch, a, path):
    if arch == "timm":
        pw = shape_of(sd, TRUNK + "patch_embed.proj.weight", path)
        pos = shape_of(sd, TRUNK + "pos_embed", path)
        tokens = pos[1] if len(pos) == 3 and pos[0] == 1 else -1
        fc1 = shape_of(sd, TRUNK + "blocks.0.mlp.fc1.weight", path)
        layers = count_blocks(sd, TRUNK + "blocks.", path)
    else:
        pw = shape_of(sd, "visual.conv1.weight", path)
        pos = shape_of(sd, "visual.positional_embedding", path)
        tokens = pos[0] - 1 if len(pos) == 2 else -1
        fc1 = shape_of(sd, "visual.transformer.resblocks.0.mlp.c_fc.weight", path)
        layers = count_blocks(sd, "visual.transformer.resblocks.", path)
    if len(pw) != 4 or pw[1] != 3 or pw[2] != pw[3]:
        raise ConvertError(f"{path}: patch conv weight: expected [W, 3, p, p], got {pw}")
    w, p = pw[0], pw[2]
    g = int(round(max(tokens, 0) ** 0.5))
    if tokens <= 0 or g * g != tokens:
        raise ConvertError(f"{path}: positional table {pos} does not hold a square grid of "
                           f"patches (width {w})")
    c = {"arch": arch, "width": w, "patch_size": p, "image_size": g * p, "layers": layers,
         "mlp": fc1[0]}
    if arch == "timm":
        if a.act == "quick_gelu":
            raise ConvertError("--act quick_gelu: timm SigLIP towers use exact GELU")
        c["embed_dim"] = w
    else:
        if a.act is None:
            raise ConvertError(f"{path}: an open_clip tower: --act gelu|quick_gelu is required "
                               "(the activation is not in the weights)")
        c["embed_dim"] = shape_of(sd, "visual.proj", path)[-1]
    hw = a.head_width or HEAD_WIDTH_BY_WIDTH.get(w, 64)
    if w % hw != 0:
        raise ConvertError(f"--head-width {hw} does not divide the width {w}")
    c["head_width"] = hw
    return c


def config_json(c, a, src, kind, skipped):
    timm = c["arch"] == "timm"
    v = {"image_size": c["image_size"], "patch_size": c["patch_size"], "width": c["width"],
         "layers": c["layers"], "head_width": c["head_width"], "mlp_ratio": c["mlp"] / c["width"]}
    if timm:
        shape = (c["width"], c["patch_size"], c["image_size"], c["layers"])
        name = {(768, 16, 224, 12): "vit_base_patch16_siglip_224",
                (1152, 14, 224, 27): "vit_so400m_patch14_siglip_224"}.get(shape, "vit_siglip_map")
        v.update({"timm_model_name": name,
                  "timm_pool": "map", "timm_proj": "none"})
    return {
        "embed_dim": c["embed_dim"],
        "vision_cfg": v,
        "quick_gelu": (a.act == "quick_gelu"),
        "layer_norm_eps": 1e-6 if timm else 1e-5,
        "mean": a.mean or ([0.5] * 3 if timm else OPENAI_MEAN),
        "std": a.std or ([0.5] * 3 if timm else OPENAI_STD),
        "source": {"file": os.path.basename(src), "format": kind,
                   "layout": "timm MAP (visual.trunk.*)" if timm else "open_clip (visual.*)",
                   "skipped_text_tensors": skipped, "converter": "tools/convert_tower.py"},
    }


def safetensors_pieces(tensors):
    header, offset = {}, 0
    for name, arr in tensors:
        header[name] = {"dtype": "F32", "shape": list(arr.shape),
                        "data_offsets": [offset, offset + arr.nbytes]}
        offset += arr.nbytes
    h = json.dumps(header, separators=(",", ":")).encode("utf-8")
    h += b" " * ((8 - len(h) % 8) % 8)
    return [len(h).to_bytes(8, "little"), h] + [
        arr.astype("<f4", copy=False).tobytes() for _, arr in tensors]


def convert(a):
    sd, kind = load_state_dict(a.weights, a.trust_pickle)
    sd, arch, added = normalise_names(sd, a.weights)

    def orig(k):  # the name as the file spells it
        return k[len(added):] if added and k.startswith(added) else k

    c = derive(sd, arch, a, a.weights)
    if c["mlp"] * 1.0 / c["width"] * c["width"] != c["mlp"]:
        raise ConvertError(f"mlp width {c['mlp']} / width {c['width']} is not exact in a double")
    specs = timm_specs(c) if arch == "timm" else open_clip_specs(c)
    skipped = sorted(k for k in sd if k not in specs and is_text_key(k))
    unknown = sorted(orig(k) for k in sd if k not in specs and not is_text_key(k))
    if unknown:
        raise ConvertError(f"{a.weights}: unrecognised tensors for a {arch} tower: {unknown[:10]}"
                           + (f" (+{len(unknown) - 10} more)" if len(unknown) > 10 else ""))
    tensors = []
    for name, shape in specs.items():
        if name not in sd:
            raise ConvertError(f"{a.weights}: missing tensor '{orig(name)}' (shape {shape})")
        arr = to_f32(orig(name), sd[name])
        if list(arr.shape) != shape:
            raise ConvertError(f"{a.weights}: tensor '{orig(name)}': expected shape {shape}, got "
                               f"{list(arr.shape)}")
        tensors.append((name, arr))
    cfg = config_json(c, a, a.weights, kind, len(skipped))
    out = os.path.abspath(a.out)
    parent = os.path.dirname(out)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".convert_tower.", dir=parent)
    try:
        with open(os.path.join(tmp, "visual.safetensors"), "wb") as f:
            for piece in safetensors_pieces(tensors):
                f.write(piece)
        with open(os.path.join(tmp, "config.json"), "w") as f:
            f.write(json.dumps(cfg, indent=2) + "\n")
        os.makedirs(out, exist_ok=True)
        for name in ("visual.safetensors", "config.json"):
            os.replace(os.path.join(tmp, name), os.path.join(out, name))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return cfg, len(skipped)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("weights")
    p.add_argument("--out", required=True, help="tower directory to write")
    p.add_argument("--act", choices=["gelu", "quick_gelu"], default=None,
                   help="open_clip towers: the activation (required); timm: gelu only")
    p.add_argument("--head-width", type=int, default=0)
    p.add_argument("--mean", type=float, nargs=3, default=None)
    p.add_argument("--std", type=float, nargs=3, default=None)
    p.add_argument("--trust-pickle", action="store_true")
    a = p.parse_args(argv)
    try:
        cfg, skipped = convert(a)
    except ConvertError as e:
        print(f"convert_tower: {e}", file=sys.stderr)
        return 1
    v = cfg["vision_cfg"]
    print(f"wrote {a.out}: {cfg['source']['layout']}, image {v['image_size']}, patch "
          f"{v['patch_size']}, width {v['width']}, layers {v['layers']}, embed {cfg['embed_dim']}"
          f" ({skipped} text-tower tensors skipped)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
