#!/usr/bin/env python3
"""Rewrite a safetensors file with every F32 tensor stored as F16 (round to nearest even).

    python3 tools/safetensors_to_f16.py IN.safetensors OUT.safetensors

Used to ship a model directory under the 20 MB limit: the runtime's SafeTensors::read_f32 (and
the libtorch baselines, which read through it) widen F16 back to float32 at load, so the model
computes in float32 with F16-rounded weights; its model card reports the quality measured on the
rewritten file. Other dtypes, the tensor order, names, shapes and __metadata__ are kept; the
metadata gains "converted": "F32->F16". A tensor whose values overflow F16 (|x| > 65504) is an
error naming it, nothing is written.
"""

import json
import struct
import sys

import numpy as np


def main(argv):
    if len(argv) != 3:
        print(__doc__.strip().split("\n\n")[1], file=sys.stderr)
        return 2
    src, dst = argv[1], argv[2]
    with open(src, "rb") as f:
        raw = f.read()
    if len(raw) < 8:
        print(f"{src}: too short for a safetensors file", file=sys.stderr)
        return 1
    (n,) = struct.unpack("<Q", raw[:8])
    try:
        header = json.loads(raw[8:8 + n])
    except ValueError as e:
        print(f"{src}: invalid header JSON: {e}", file=sys.stderr)
        return 1
    data = raw[8 + n:]
    meta = dict(header.pop("__metadata__", {}) or {})
    meta["converted"] = "F32->F16"
    out_header, chunks, offset = {"__metadata__": meta}, [], 0
    for name, t in sorted(header.items(), key=lambda kv: kv[1]["data_offsets"][0]):
        b, e = t["data_offsets"]
        blob = data[b:e]
        dtype = t["dtype"]
        if dtype == "F32":
            a = np.frombuffer(blob, dtype="<f4")
            if a.size and np.abs(a).max() > 65504.0:
                print(f"{src}: tensor '{name}' has values beyond the F16 range", file=sys.stderr)
                return 1
            blob = a.astype("<f2").tobytes()
            dtype = "F16"
        out_header[name] = {"dtype": dtype, "shape": t["shape"],
                            "data_offsets": [offset, offset + len(blob)]}
        chunks.append(blob)
        offset += len(blob)
    h = json.dumps(out_header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    with open(dst, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for c in chunks:
            f.write(c)
    print(f"wrote {dst}: {offset} data bytes (from {len(data)})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
