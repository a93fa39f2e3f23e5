#!/usr/bin/python3
"""Export an AnomNOVIC-RT MAE model directory to ONNX, for the ONNX Runtime baseline of
`anomnovic bench mae` (docs/onnxruntime.md).

Usage: tools/export_mae_onnx.py MODEL_DIR OUT.onnx [--batch N] [--opset 17]

MODEL_DIR holds config.json and model.safetensors (schema: docs/runtime.md). The graph computes
the same function as runtime/models/mae.cpp at 0 % masking (models.md section 3.3):

  input  "input"  [N, in_channels, H, W] float32, already normalized (as MaeModel::input())
  output "output" [N, out_channels, H, W] float32, the decoder output after unpatchify with
                  channel-fastest patch vectors (models.md section 3.3 step 6), as
                  MaeModel::output()

The batch N is fixed in the graph (static shapes everywhere). Patch embedding is a Conv with
stride = kernel = patch; layer norm is LayerNormalization (opset >= 17); every linear layer is
MatMul (weight stored transposed, [in, out]) + Add; GELU is the exact erf form; attention is
Reshape / Transpose / MatMul / Softmax per head, scores scaled by head_dim^-0.5.

Needs only Debian's python3-numpy and python3-onnx (1.12 or later); no torch.
"""
import argparse
import json
import math
import struct
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

_DTYPES = {"F32": np.float32, "F16": np.float16, "BF16": None}


def read_safetensors(path):
    """name -> float32 ndarray. F32, F16 and BF16 tensors; other dtypes are errors."""
    with open(path, "rb") as f:
        raw = f.read()
    if len(raw) < 8:
        sys.exit(f"{path}: too short for a safetensors header")
    (n,) = struct.unpack("<Q", raw[:8])
    if 8 + n > len(raw):
        sys.exit(f"{path}: header length {n} runs past the end of the file ({len(raw)} bytes)")
    header = json.loads(raw[8:8 + n])
    data = memoryview(raw)[8 + n:]
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dtype, shape, (b, e) = info["dtype"], info["shape"], info["data_offsets"]
        if dtype not in _DTYPES:
            sys.exit(f"{path}: tensor '{name}': dtype {dtype}, expected F32, F16 or BF16")
        if dtype == "BF16":
            u = np.frombuffer(data[b:e], dtype="<u2").astype(np.uint32) << 16
            a = u.view(np.float32)
        else:
            a = np.frombuffer(data[b:e], dtype=np.dtype(_DTYPES[dtype]).newbyteorder("<"))
        out[name] = a.astype(np.float32).reshape(shape)
    return out


class Builder:
    def __init__(self, weights):
        self.w = weights
        self.nodes = []
        self.inits = []
        self.used = set()
        self.n = 0

    def tensor(self, name, shape):
        if name not in self.w:
            sys.exit(f"model.safetensors: no tensor '{name}'")
        a = self.w[name]
        if list(a.shape) != list(shape):
            sys.exit(f"model.safetensors: tensor '{name}': shape {list(a.shape)}, expected {shape}")
        self.used.add(name)
        return a

    def const(self, array, name=None):
        name = name or f"c{len(self.inits)}"
        # copy(order="C"), not np.ascontiguousarray: that turns 0-d arrays into 1-d ones.
        self.inits.append(numpy_helper.from_array(np.asarray(array).copy(order="C"), name))
        return name

    def i64(self, values):
        return self.const(np.array(values, dtype=np.int64))

    def op(self, op_type, inputs, **attrs):
        self.n += 1
        out = f"{op_type.lower()}_{self.n}"
        self.nodes.append(helper.make_node(op_type, inputs, [out], name=out, **attrs))
        return out

    def linear(self, x, prefix, k, n):
        w = self.tensor(prefix + ".weight", [n, k])  # nn.Linear layout [out, in]
        b = self.tensor(prefix + ".bias", [n])
        y = self.op("MatMul", [x, self.const(w.T, prefix + ".weight_t")])
        return self.op("Add", [y, self.const(b, prefix + ".bias")])

    def layer_norm(self, x, prefix, d, eps):
        g = self.const(self.tensor(prefix + ".weight", [d]), prefix + ".weight")
        b = self.const(self.tensor(prefix + ".bias", [d]), prefix + ".bias")
        return self.op("LayerNormalization", [x, g, b], axis=-1, epsilon=eps)

    def gelu(self, x):  # 0.5 x (1 + erf(x / sqrt 2))
        e = self.op("Erf", [self.op("Div", [x, self.const(np.array(math.sqrt(2.0), np.float32))])])
        e = self.op("Add", [e, self.const(np.array(1.0, np.float32))])
        return self.op("Mul", [self.op("Mul", [x, e]), self.const(np.array(0.5, np.float32))])

    def block(self, x, prefix, batch, tokens, d, heads, hidden, eps):
        hd = d // heads
        h = self.layer_norm(x, prefix + ".norm1", d, eps)
        qkv = self.linear(h, prefix + ".attn.qkv", d, 3 * d)
        qkv = self.op("Reshape", [qkv, self.i64([batch, tokens, 3, heads, hd])])
        qkv = self.op("Transpose", [qkv], perm=[2, 0, 3, 1, 4])  # [3, N, heads, T, hd]
        q, k, v = (self.op("Gather", [qkv, self.const(np.array(i, np.int64))], axis=0)
                   for i in range(3))
        s = self.op("MatMul", [q, self.op("Transpose", [k], perm=[0, 1, 3, 2])])
        s = self.op("Mul", [s, self.const(np.array(hd ** -0.5, np.float32))])
        o = self.op("MatMul", [self.op("Softmax", [s], axis=-1), v])  # [N, heads, T, hd]
        o = self.op("Transpose", [o], perm=[0, 2, 1, 3])
        o = self.op("Reshape", [o, self.i64([batch, tokens, d])])
        x = self.op("Add", [x, self.linear(o, prefix + ".attn.proj", d, d)])
        h = self.layer_norm(x, prefix + ".norm2", d, eps)
        h = self.gelu(self.linear(h, prefix + ".mlp.fc1", d, hidden))
        return self.op("Add", [x, self.linear(h, prefix + ".mlp.fc2", hidden, d)])


def build(cfg, weights, batch, opset):
    size, p = cfg["image_size"], cfg["patch_size"]
    cin, cout = cfg["in_channels"], cfg["out_channels"]
    d, depth, heads = (cfg["encoder"][k] for k in ("width", "depth", "heads"))
    dd, ddepth, dheads = (cfg["decoder"][k] for k in ("width", "depth", "heads"))
    eps = float(cfg["layer_norm_eps"])
    g = size // p
    T = g * g + 1
    hidden, dhidden = int(d * cfg["mlp_ratio"]), int(dd * cfg["mlp_ratio"])

    B = Builder(weights)
    # Patch embedding: Conv p x p, stride p -> [N, d, g, g] -> [N, g*g, d], + pos_embed[1:].
    pw = B.const(B.tensor("patch_embed.proj.weight", [d, cin, p, p]), "patch_embed.proj.weight")
    pb = B.const(B.tensor("patch_embed.proj.bias", [d]), "patch_embed.proj.bias")
    x = B.op("Conv", ["input", pw, pb], kernel_shape=[p, p], strides=[p, p])
    x = B.op("Transpose", [B.op("Reshape", [x, B.i64([batch, d, g * g])])], perm=[0, 2, 1])
    pos = B.tensor("pos_embed", [1, T, d])
    x = B.op("Add", [x, B.const(pos[:, 1:, :], "pos_embed_patches")])
    # CLS row: cls_token + pos_embed[0], the same for every item.
    cls = B.tensor("cls_token", [1, 1, d]) + pos[:, :1, :]
    cls = B.const(np.repeat(cls, batch, axis=0), "cls_row")
    x = B.op("Concat", [cls, x], axis=1)
    for i in range(depth):
        x = B.block(x, f"blocks.{i}", batch, T, d, heads, hidden, eps)
    x = B.layer_norm(x, "norm", d, eps)
    B.tensor("mask_token", [1, 1, dd])  # checked, unused at 0 % masking
    x = B.linear(x, "decoder_embed", d, dd)
    x = B.op("Add", [x, B.const(B.tensor("decoder_pos_embed", [1, T, dd]), "decoder_pos_embed")])
    for i in range(ddepth):
        x = B.block(x, f"decoder_blocks.{i}", batch, T, dd, dheads, dhidden, eps)
    x = B.layer_norm(x, "decoder_norm", dd, eps)
    x = B.linear(x, "decoder_pred", dd, p * p * cout)
    # Drop CLS, then unpatchify: pred[n, hi*g+wj, (py*p+px)*C+c] -> image[n, c, hi*p+py, wj*p+px].
    x = B.op("Slice", [x, B.i64([1]), B.i64([T]), B.i64([1])])
    x = B.op("Reshape", [x, B.i64([batch, g, g, p, p, cout])])
    x = B.op("Transpose", [x], perm=[0, 5, 1, 3, 2, 4])
    y = B.nodes[-1].output[0]
    B.nodes.append(helper.make_node("Reshape", [y, B.i64([batch, cout, size, size])], ["output"],
                                    name="unpatchify"))
    unused = sorted(set(weights) - B.used)
    if unused:
        sys.exit(f"model.safetensors: unexpected tensors: {', '.join(unused[:5])}")

    graph = helper.make_graph(
        B.nodes, "anomnovic_mae",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [batch, cin, size, size])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, [batch, cout, size, size])],
        initializer=B.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)],
                              producer_name="anomnovic tools/export_mae_onnx.py")
    model.ir_version = 8  # ONNX 1.10+; what ONNX Runtime 1.29+ reads
    return model


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model_dir")
    ap.add_argument("out")
    ap.add_argument("--batch", type=int, default=1, help="fixed batch of the graph (default 1)")
    ap.add_argument("--opset", type=int, default=17, help="ONNX opset, >= 17 (default 17)")
    a = ap.parse_args()
    if a.opset < 17:
        sys.exit("--opset: LayerNormalization needs opset 17 or later")
    if not 1 <= a.batch <= 64:
        sys.exit("--batch: expected 1..64")
    with open(f"{a.model_dir}/config.json") as f:
        cfg = json.load(f)
    if cfg.get("architecture") != "mae_vit":
        sys.exit(f"{a.model_dir}/config.json: architecture: expected \"mae_vit\"")
    weights = read_safetensors(f"{a.model_dir}/model.safetensors")
    model = build(cfg, weights, a.batch, a.opset)
    onnx.save(model, a.out)
    onnx.checker.check_model(a.out, full_check=True)  # full_check: strict shape inference too
    ops = {}
    for n in model.graph.node:
        ops[n.op_type] = ops.get(n.op_type, 0) + 1
    print(f"{a.out}: opset {a.opset}, batch {a.batch}, {len(model.graph.node)} nodes "
          f"{dict(sorted(ops.items()))}")


if __name__ == "__main__":
    main()
