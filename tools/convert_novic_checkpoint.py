#!/usr/bin/env python3
"""NOVIC checkpoint (.train / .model) -> AnomNOVIC-RT decoder-only model directory.

    python3 tools/convert_novic_checkpoint.py ovod_chunkNNNN_<stamp>.train --out DIR
        (--tokenizer-vocab bpe_simple_vocab_16e6.txt.gz | --tokenizer-spm spiece.model)
        [--tower-dir TOWER] [--ignore-cfg-key KEY ...] [--trust-pickle]

Input: a torch.save zip archive as NOVIC's train.py writes it (models.md section 1.2): a dict with
cfg_flat, target_config, data_config, model_state_dict, target_nouns, num_invalid_target_nouns
and, in .train files, the training state (optimizer, schedulers, AMP scaler, train loop).
Output (docs/novic.md, "Decoder-only model directory"):
  DIR/config.json                    model sizes, target config, vocab.nouns / compact_tokens
  DIR/model.safetensors              model_state_dict, every tensor byte for byte (F32/F16/BF16,
                                     sorted names, as the fixture's decoder.safetensors)
  DIR/bpe_simple_vocab_16e6.txt.gz   copy of --tokenizer-vocab (infer decoder --classes), or
  DIR/spiece.model                   copy of --tokenizer-spm, with config.json "tokenizer":
                                     {"type": "sentencepiece", ...} (SigLIP models, NOVIC ta4)
  DIR/tower/                         with --tower-dir: a copy of an already converted image tower
                                     directory (config.json + visual.safetensors, what
                                     ClipTower::load reads); then DIR is a full classifier
                                     (docs/novic.md, "Classifier model directory"). Its
                                     config.json embed_dim must equal the decoder's embed_dim.

The checkpoint holds the target nouns but not their token sequences, so the nouns are tokenized
here with the CLIP byte-level BPE from --tokenizer-vocab (open_clip's file; the HF CLIP tokenizer
NOVIC uses for DFN5B has the same id table): NFC, whitespace collapse, lower case, the CLIP
pre-tokenizer split, BPE; then [ids..., eot] mapped through target_config.compact_map. A noun
with a token the checkpoint's compact map does not know, or longer than token_length, is an
error (wrong tokenizer file). A SigLIP checkpoint (cfg_flat.embedder_spec names SigLIP, e.g.
ta4's openclip:timm/ViT-B-16-SigLIP) needs --tokenizer-spm instead: open_clip's canonicalize
clean, then SentencePiece ids + [eos] (class SigLipSpm); compact id 0 is then the tokenizer's pad
id (compact_unmap[0]) and the end id maps to 0 too, as NOVIC's create_target_config builds it.
Which of the two a checkpoint needs follows from its embedder_spec; the other is refused.

Nothing is guessed: every cfg_flat key must be one this script knows (architecture keys must
have the value the runtime implements and agree with the tensor shapes; training-only keys are
listed below and ignored), every target_config / data_config / top-level key must be known,
every state-dict tensor must be one of the runtime's (novic_decoder_tensor_specs) with the
shape implied by the config; the causality_mask buffer, if present, must be the mask the runtime
builds. --ignore-cfg-key KEY declares an unknown cfg_flat key irrelevant (recorded in
config.json source.ignored_cfg_keys). Errors: message naming the key, exit code 1, nothing
written (files are assembled in a temporary directory and moved into DIR at the end).

The pickle is read with a restricted unpickler (only OrderedDict, torch tensors/storages and
dtypes); --trust-pickle lifts that for files from a trusted source that need other globals.
"""

import argparse
import fractions
import gzip
import hashlib
import json
import math
import os
import re
import shutil
import sys
import tempfile
import unicodedata

TOP_LEVEL_MODEL = {"cfg_flat", "target_config", "data_config", "model_state_dict", "target_nouns",
                   "num_invalid_target_nouns"}
# Training state that train.py adds to .train files (train.py: load_decoder_checkpoint users).
TOP_LEVEL_TRAIN = {"train_loop_config", "train_loop_state", "optimizer_type",
                   "optimizer_state_dict", "scheduler_warmup_state_dict", "scheduler_state_dict",
                   "amp_scaler_enabled", "amp_scaler_state_dict"}

# cfg_flat keys whose values determine the decoder's structure or output: value required.
CFG_REQUIRED_VALUES = {
    "model": "PrefixedIterDecoder",
    "vocab_quant": False,          # True pads the logits rows to a multiple of 64
    "mlp_hidden_layer": "none",    # a hidden MLP layer is not implemented
    "layer_activation": "gelu",
    "layer_norm_first": True,
    "layer_bias": False,
    "logits_bias": False,
    "weight_tying": True,
    "strictly_causal": False,
    "init_rezero_mode": "none",    # ReZero adds per-layer scale parameters
    "with_start_token": False,
    "with_end_token": True,
    "compact_ids": True,
}
# cfg_flat keys checked against the tensor shapes (see derive_config).
CFG_SHAPE_KEYS = {"hidden_dim", "feedfwd_scale", "num_layers", "num_heads", "mlp_seq_len"}
# Recorded in config.json (source), no effect on the decoder's math.
CFG_PROVENANCE = {"embedder_spec"}
# Keys without effect on the converted decoder's outputs, grouped by why.
CFG_IGNORED = set("""
    mlp_hidden_bias mlp_hidden_norm mlp_hidden_activation
    input_dropout layer_dropout enable_nested amp amp_bf16
    init_bias_zero init_mlp_mode init_mlp_unit_norm init_tfrm_mode init_tfrm_unit_norm
    init_tfrm_unit_postnorm init_tfrm_proj_layers init_zero_norm
    embedder_amp embedder_amp_bf16 embedder_compile embedder_optimum strict_embedder
    fixed_token_length auto_fixed_token_length use_masks use_weights multi_target multi_first
    fixed_multi_length num_end_loss label_smoothing
    action device allow_tf32 cudnn_bench determ determ_seed dry_run
    wandb wandb_project wandb_entity wandb_group wandb_job_type wandb_name wandb_tags
    batch_size_token batch_size_embed batch_size_image embedding_dataset embedding_datasets
    batch_size dataset_workers vocab_path vocab_thres prompt_path prompt_collection
    hypernym_collection noun_cache noun_recache noun_cache_dir embedding_cache_dir
    save_embedding_cache cls_dataset cls_datasets cls_dataset_root cls_split
    load_model load_models load_models_dirnum
    gencfg gencfgs gencfgs_grid gencfg_method gencfg_topk gencfg_prior gencfg_guide gencfg_tau
    gencfg_alpha test_training test_device test_patch test_consistent test_print
    clip_clean clip_prompts measure_gap multi_target_freq captions_path template_multiplier
    sample_multiplier captions_print class_names_variant images save_targets multi_mode
    load_train_state load_lr_state chunk_scale save_every_min save_every_max save_top1_min
    save_top1_delta max_epochs max_chunks accum_factor optimizer init_lr final_lr lr_scheduler
    lr_warmup beta1 beta2 weight_decay weight_decay_1d nesterov compile gradient_clip
    loss_ewa_halflife last_dropout_chunks last_dropout_factor
    mean_shift mean_shift_path noise_scheme noise_vec_norm noise_angle_min noise_angle_max
    noise_angle_std noise_mix_ratio fix_force_vtx
    eval_train eval_guided eval_debug eval_samples_max eval_images eval_images_dir
    infer_log infer_texts infer_images infer_image_dir infer_all_images_dir infer_ann_json
    infer_ann_json_update infer_guided infer_guide_dataset infer_guide_targets infer_debug
    infer_pred_json load_pred_jsons pred_image_dir pred_ann_json pfmt_type pfmt_topk
    pfmt_model_spec pfmt_sort fmt_type fmt_models fmt_model_hosts fmt_hosts fmt_min_ago
    fmt_max_ago fmt_min_stamp fmt_max_stamp fmt_sort wiki_collect_dir sample_input_dir
    sample_output_dir sample_count sample_special sample_special_mean sample_special_factor
""".split())

TARGET_CONFIG_KEYS = {"vocab_size", "token_dtype", "mask_dtype", "start_token_id", "end_token_id",
                      "pad_token_id", "compact_ids", "compact_map", "compact_unmap",
                      "fixed_token_length", "token_length", "use_masks"}
# embedding_dataset.DataConfig: training data layout only (infer.py builds its own).
DATA_CONFIG_KEYS = {"use_weights", "unit_weights", "multi_target", "multi_first", "full_targets",
                    "fixed_multi_length", "multi_length"}

SAFETENSORS_DTYPES = {"float32": "F32", "float16": "F16", "bfloat16": "BF16"}
BPE_FILE = "bpe_simple_vocab_16e6.txt.gz"
SPM_FILE = "spiece.model"
LAYER_NORM_EPS = 1e-5  # torch.nn.LayerNorm default, used by PrefixedIterDecoder everywhere


class ConvertError(Exception):
    pass


# --------------------------------------------------------------------------------------------
# Restricted checkpoint loading

STORAGE_DTYPES = {"FloatStorage": "float32", "DoubleStorage": "float64", "HalfStorage": "float16",
                  "BFloat16Storage": "bfloat16", "LongStorage": "int64", "IntStorage": "int32",
                  "ShortStorage": "int16", "CharStorage": "int8", "ByteStorage": "uint8",
                  "BoolStorage": "bool"}
TORCH_DTYPE_NAMES = set(STORAGE_DTYPES.values())


def load_zip_checkpoint(path):
    """torch.save zip archive -> object, with a restricted unpickler: the only globals allowed
    are collections.OrderedDict, torch._utils._rebuild_tensor_v2, torch.<T>Storage and torch
    dtypes; tensors are rebuilt here from the archive's raw storages (little-endian)."""
    import pickle
    import zipfile

    import torch
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise ConvertError(f"{path}: cannot load as a torch checkpoint: not a torch.save zip "
                           f"archive ({e})") from e
    with zf:
        pkls = [n for n in zf.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pkls) != 1:
            raise ConvertError(f"{path}: cannot load as a torch checkpoint: expected one "
                               f"<name>/data.pkl in the zip archive, found {len(pkls)}")
        prefix = pkls[0][:-len("data.pkl")]
        if prefix + "byteorder" in zf.namelist() and \
                zf.read(prefix + "byteorder").strip() != b"little":
            raise ConvertError(f"{path}: big-endian tensor storages are not supported")
        storages = {}

        def rebuild_tensor(storage, offset, size, stride, *unused):
            return storage.as_strided(tuple(size), tuple(stride), offset)

        class Unpickler(pickle.Unpickler):
            def find_class(self, module, name):
                if (module, name) == ("collections", "OrderedDict"):
                    return super().find_class(module, name)
                if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
                    return rebuild_tensor
                if module == "torch" and name in STORAGE_DTYPES:
                    return ("storage-type", STORAGE_DTYPES[name])
                if module == "torch" and name in TORCH_DTYPE_NAMES:
                    return getattr(torch, name)
                raise ConvertError(f"the pickle needs the global {module}.{name}, which the "
                                   "restricted loader does not allow (use --trust-pickle for a "
                                   "trusted file)")

            def persistent_load(self, pid):
                if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                        and isinstance(pid[1], tuple) and pid[1][0] == "storage-type"):
                    raise ConvertError(f"unsupported persistent id {pid!r:.80}")
                key = str(pid[2])
                if key not in storages:
                    dtype = getattr(torch, pid[1][1])
                    raw = bytearray(zf.read(f"{prefix}data/{key}"))
                    storages[key] = (torch.frombuffer(raw, dtype=dtype) if raw
                                     else torch.empty(0, dtype=dtype))
                return storages[key]

        try:
            with zf.open(pkls[0]) as f:
                return Unpickler(f, encoding="utf-8").load()
        except ConvertError as e:
            raise ConvertError(f"{path}: {e}") from e
        except Exception as e:  # noqa: BLE001 (any unpickling error is reported with the file)
            raise ConvertError(f"{path}: cannot load as a torch checkpoint: {e}") from e


def load_checkpoint(path, trust):
    import torch
    if not os.path.isfile(path):
        raise ConvertError(f"{path}: no such file")
    if not trust:
        return load_zip_checkpoint(path)
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001
        raise ConvertError(f"{path}: cannot load as a torch checkpoint: {e}") from e


# --------------------------------------------------------------------------------------------
# CLIP byte-level BPE (open_clip SimpleTokenizer id table; HF CLIP normalisation)

def bytes_to_unicode():
    bs = (list(range(ord("!"), ord("~") + 1)) + list(range(ord("\u00a1"), ord("\u00ac") + 1))
          + list(range(ord("\u00ae"), ord("\u00ff") + 1)))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, (chr(c) for c in cs)))


class ClipBpe:
    NUM_MERGES = 49152 - 256 - 2

    option = "--tokenizer-vocab"

    def __init__(self, path):
        self.path = path
        try:
            with gzip.open(path, "rt", encoding="utf-8") as f:
                lines = f.read().split("\n")
        except (OSError, UnicodeDecodeError, EOFError) as e:
            raise ConvertError(f"--tokenizer-vocab {path}: cannot read as a gzipped BPE merges "
                               f"file: {e}") from e
        merges = [tuple(m.split()) for m in lines[1:1 + self.NUM_MERGES]]
        if len(merges) != self.NUM_MERGES or any(len(m) != 2 for m in merges):
            raise ConvertError(f"--tokenizer-vocab {path}: expected {self.NUM_MERGES} merge lines "
                               "of two symbols after the header (open_clip's "
                               "bpe_simple_vocab_16e6.txt.gz)")
        self.byte_encoder = bytes_to_unicode()
        vocab = list(self.byte_encoder.values())
        vocab += [v + "</w>" for v in vocab]
        vocab += ["".join(m) for m in merges]
        vocab += ["<start_of_text>", "<end_of_text>"]
        self.encoder = dict(zip(vocab, range(len(vocab))))
        self.vocab_size = len(vocab)
        self.sot, self.eot = len(vocab) - 2, len(vocab) - 1
        self.pad_ids = {self.eot}  # NOVIC pads CLIP tokenizations with the end token
        self.ranks = dict(zip(merges, range(len(merges))))

    def bpe(self, piece):
        word = tuple(piece[:-1]) + (piece[-1] + "</w>",)
        while len(word) > 1:
            pairs = set(zip(word[:-1], word[1:]))
            best = min(pairs, key=lambda p: self.ranks.get(p, math.inf))
            if best not in self.ranks:
                break
            out, i = [], 0
            while i < len(word):
                if i < len(word) - 1 and word[i] == best[0] and word[i + 1] == best[1]:
                    out.append(best[0] + best[1])
                    i += 2
                else:
                    out.append(word[i])
                    i += 1
            word = tuple(out)
        return word

    @staticmethod
    def split(text):
        """'s|'t|'re|'ve|'m|'ll|'d|[\\p{L}]+|[\\p{N}]|[^\\s\\p{L}\\p{N}]+ (first match wins)."""
        def cls(c):
            if c.isspace():
                return "s"
            cat = unicodedata.category(c)
            return "L" if cat.startswith("L") else "N" if cat.startswith("N") else "o"
        pieces, i, n = [], 0, len(text)
        while i < n:
            c = cls(text[i])
            if text[i] == "'" and (text[i:i + 3] in ("'re", "'ve", "'ll")
                                   or text[i:i + 2] in ("'s", "'t", "'m", "'d")):
                k = 3 if text[i:i + 3] in ("'re", "'ve", "'ll") else 2
                pieces.append(text[i:i + k])
                i += k
            elif c == "s":
                i += 1
            elif c == "N":
                pieces.append(text[i])
                i += 1
            else:
                j = i + 1
                while j < n and cls(text[j]) == c:
                    j += 1
                pieces.append(text[i:j])
                i = j
        return pieces

    def encode(self, text):
        text = re.sub(r"\s+", " ", unicodedata.normalize("NFC", text)).lower()
        ids = []
        for piece in self.split(text):
            symbols = "".join(self.byte_encoder[b] for b in piece.encode("utf-8"))
            ids.extend(self.encoder[s] for s in self.bpe(symbols))
        return ids


class SigLipSpm:
    """open_clip HFTokenizer(clean="canonicalize") over a SentencePiece model (SigLIP, NOVIC ta4).

    basic_clean (ftfy.fix_text if the ftfy module is importable, else only NFC; html.unescape
    twice; strip), then open_clip's canonicalize_text ('_' -> ' ', string.punctuation removed,
    lower case, whitespace collapse), then SentencePiece ids; NOVIC's target is ids + [eos].
    For canonical text (all NOVIC nouns) the HF fast tokenizer NOVIC runs gives the same ids.
    """

    option = "--tokenizer-spm"

    def __init__(self, path):
        self.path = path
        try:
            import sentencepiece
        except ImportError as e:
            raise ConvertError("--tokenizer-spm needs the sentencepiece module (Debian "
                               "python3-sentencepiece)") from e
        if not os.path.isfile(path):
            raise ConvertError(f"--tokenizer-spm {path}: no such file")
        self.sp = sentencepiece.SentencePieceProcessor()
        try:
            self.sp.Load(path)
        except (OSError, RuntimeError) as e:
            raise ConvertError(f"--tokenizer-spm {path}: not a SentencePiece model: {e}") from e
        self.vocab_size = self.sp.GetPieceSize()
        self.eot = self.sp.eos_id()
        if self.eot < 0:
            raise ConvertError(f"--tokenizer-spm {path}: the model has no end-of-sequence piece")
        # NOVIC's pad id is the HF tokenizer's pad token: the model's pad piece, or eos.
        self.pad_ids = {self.eot} | ({self.sp.pad_id()} if self.sp.pad_id() >= 0 else set())

    @staticmethod
    def clean(text):
        import html
        import string
        try:
            import ftfy
            text = ftfy.fix_text(text)
        except ImportError:
            text = unicodedata.normalize("NFC", text)
        text = html.unescape(html.unescape(text)).strip()
        text = text.replace("_", " ").translate(str.maketrans("", "", string.punctuation))
        return " ".join(text.lower().split())

    def encode(self, text):
        return list(self.sp.EncodeAsIds(self.clean(text)))


# --------------------------------------------------------------------------------------------
# Validation and config derivation

def require_dict(ckpt, key, path):
    if key not in ckpt:
        raise ConvertError(f"{path}: missing top-level key '{key}'")
    if not isinstance(ckpt[key], dict):
        raise ConvertError(f"{path}: '{key}' is a {type(ckpt[key]).__name__}, expected a dict")
    return ckpt[key]


def check_cfg(cfg, ignore):
    unknown = sorted(k for k in cfg if k not in CFG_REQUIRED_VALUES and k not in CFG_SHAPE_KEYS
                     and k not in CFG_PROVENANCE and k not in CFG_IGNORED and k not in ignore)
    if unknown:
        raise ConvertError(f"cfg_flat: unknown keys {unknown} (not known to affect or not to "
                           "affect the decoder; pass --ignore-cfg-key KEY for each one you know "
                           "to be irrelevant)")
    for key, want in CFG_REQUIRED_VALUES.items():
        if key not in cfg:
            raise ConvertError(f"cfg_flat: missing key '{key}'")
        if type(cfg[key]) is not type(want) or cfg[key] != want:
            raise ConvertError(f"cfg_flat.{key}: {cfg[key]!r} is not supported (the runtime "
                               f"implements only {want!r})")
    for key in sorted(CFG_SHAPE_KEYS | CFG_PROVENANCE):
        if key not in cfg:
            raise ConvertError(f"cfg_flat: missing key '{key}'")


def cfg_int(cfg, key):
    v = cfg[key]
    if type(v) is not int or v < 1:
        raise ConvertError(f"cfg_flat.{key}: expected a positive integer, got {v!r}")
    return v


def check_target_config(tc, tok):
    import torch
    unknown = sorted(str(k) for k in tc if k not in TARGET_CONFIG_KEYS)
    if unknown:
        raise ConvertError(f"target_config: unknown keys {unknown}")
    for key in sorted(TARGET_CONFIG_KEYS):
        if key not in tc:
            raise ConvertError(f"target_config: missing key '{key}'")
    fixed = {"start_token_id": None, "end_token_id": 0, "pad_token_id": 0, "compact_ids": True,
             "token_dtype": torch.int64, "mask_dtype": torch.bool}
    for key, want in fixed.items():
        if tc[key] != want or type(tc[key]) is not type(want):
            raise ConvertError(f"target_config.{key}: {tc[key]!r}, expected {want!r}")
    for key in ("fixed_token_length", "use_masks"):
        if type(tc[key]) is not bool:
            raise ConvertError(f"target_config.{key}: expected a bool, got {tc[key]!r}")
    for key in ("vocab_size", "token_length"):
        if type(tc[key]) is not int or tc[key] < 2:
            raise ConvertError(f"target_config.{key}: expected an integer >= 2, got {tc[key]!r}")
    V = tc["vocab_size"]
    cmap, cunmap = tc["compact_map"], tc["compact_unmap"]
    for key, t in (("compact_map", cmap), ("compact_unmap", cunmap)):
        if not isinstance(t, torch.Tensor) or t.dtype != torch.int64 or t.dim() != 1:
            raise ConvertError(f"target_config.{key}: expected a 1-D int64 tensor")
    if cunmap.numel() != V:
        raise ConvertError(f"target_config.compact_unmap: {cunmap.numel()} entries but "
                           f"target_config.vocab_size = {V}")
    if cmap.numel() != tok.vocab_size:
        raise ConvertError(f"target_config.compact_map: {cmap.numel()} entries but the tokenizer "
                           f"({tok.option} {tok.path}) has {tok.vocab_size} ids")
    cmap_l, cunmap_l = cmap.tolist(), cunmap.tolist()
    if cunmap_l[0] not in tok.pad_ids or cmap_l[tok.eot] != 0:
        raise ConvertError(f"target_config: compact id 0 must be the tokenizer's pad / end token "
                           f"{sorted(tok.pad_ids)} with compact_map[end {tok.eot}] = 0 "
                           f"(compact_unmap[0] = {cunmap_l[0]}, "
                           f"compact_map[{tok.eot}] = {cmap_l[tok.eot]})")
    for i, c in enumerate(cunmap_l):
        if not 0 <= c < len(cmap_l) or cmap_l[c] != i:
            raise ConvertError(f"target_config: compact_unmap[{i}] = {c} is not inverted by "
                               "compact_map")
    # NOVIC maps both the pad and the end id to 0 (create_target_config).
    zeros = {cunmap_l[0], tok.eot}
    used = sum(1 for c in cmap_l if c >= 0)
    if used != V + len(zeros) - 1 or any(not -1 <= c < V for c in cmap_l) \
            or sum(1 for c in cmap_l if c == 0) != len(zeros):
        raise ConvertError(f"target_config.compact_map: {used} non-negative entries (expected "
                           f"vocab_size = {V} plus the end id where it differs from the pad id, "
                           f"values in [-1, {V}))")
    return cmap_l, cunmap_l


def parse_feedfwd_scale(v):
    try:
        return fractions.Fraction(v)
    except (TypeError, ValueError, ZeroDivisionError) as e:
        raise ConvertError(f"cfg_flat.feedfwd_scale: {v!r} is not a fraction") from e


def expected_specs(c):
    """Name -> shape, the same list as runtime novic_decoder_tensor_specs()."""
    H, K, P, V, L = c["hidden_dim"], c["feedfwd_dim"], c["mlp_seq_len"], c["vocab_size"], \
        c["num_layers"]
    s = {"embed_mlp.mlp.0.weight": [P * H, c["embed_dim"]], "logits_linear.weight": [V, H],
         "pos_embedding.embedding.weight": [c["max_seq_len"], H]}
    for i in range(L):
        p = f"transformer.layers.{i}."
        s[p + "self_attn.in_proj_weight"] = [3 * H, H]
        s[p + "self_attn.out_proj.weight"] = [H, H]
        s[p + "linear1.weight"] = [K, H]
        s[p + "linear2.weight"] = [H, K]
        s[p + "norm1.weight"] = [H]
        s[p + "norm2.weight"] = [H]
    s["transformer.norm.weight"] = [H]
    return s


def shape(sd, name):
    import torch
    if name not in sd:
        raise ConvertError(f"model_state_dict: missing tensor '{name}'")
    if not isinstance(sd[name], torch.Tensor):
        raise ConvertError(f"model_state_dict: '{name}' is a {type(sd[name]).__name__}, "
                           "not a tensor")
    return list(sd[name].shape)


def derive_config(cfg, tc, sd):
    H = cfg_int(cfg, "hidden_dim")
    heads = cfg_int(cfg, "num_heads")
    L = cfg_int(cfg, "num_layers")
    P = cfg_int(cfg, "mlp_seq_len")
    scale = parse_feedfwd_scale(cfg["feedfwd_scale"])
    K = H * scale
    if K.denominator != 1 or K <= 0:
        raise ConvertError(f"cfg_flat.feedfwd_scale: {cfg['feedfwd_scale']!r} times hidden_dim "
                           f"{H} is not a positive integer")
    K = int(K)
    if H % heads != 0:
        raise ConvertError(f"cfg_flat.hidden_dim {H} is not a multiple of cfg_flat.num_heads "
                           f"{heads}")
    V, cmax = tc["vocab_size"], tc["token_length"]
    tied = shape(sd, "logits_linear.weight")
    if len(tied) != 2 or tied[1] != H:
        raise ConvertError(f"logits_linear.weight: shape {tied}, expected [V, hidden_dim = {H}]")
    if tied[0] != V:
        raise ConvertError(f"target_config.vocab_size = {V} but logits_linear.weight has "
                           f"{tied[0]} rows")
    mlp = shape(sd, "embed_mlp.mlp.0.weight")
    if len(mlp) != 2 or mlp[0] != P * H:
        raise ConvertError(f"embed_mlp.mlp.0.weight: shape {mlp}, expected [mlp_seq_len * "
                           f"hidden_dim = {P * H}, F]")
    layer_ids = set()
    for k in sd:
        m = re.match(r"^transformer\.layers\.(\d+)\.", k)
        if m:
            layer_ids.add(int(m.group(1)))
    if layer_ids != set(range(L)):
        raise ConvertError(f"model_state_dict: transformer layer indices {sorted(layer_ids)} do "
                           f"not match cfg_flat.num_layers = {L}")
    return {
        "class": "PrefixedIterDecoder",
        "embed_dim": mlp[1], "hidden_dim": H, "num_heads": heads, "head_dim": H // heads,
        "num_layers": L, "feedfwd_scale": cfg["feedfwd_scale"], "feedfwd_dim": K,
        "mlp_seq_len": P, "max_seq_len": P + cmax - 1,
        "layer_activation": "gelu", "layer_norm_first": True, "layer_bias": False,
        "logits_bias": False, "weight_tying": True, "strictly_causal": False,
        "layer_norm_eps": LAYER_NORM_EPS, "vocab_quant": False,
        "vocab_size": V,
    }


def check_causality_mask(t, P, S):
    import torch
    if list(t.shape) != [S, S] or not t.is_floating_point():
        raise ConvertError(f"model_state_dict: causality_mask has shape {list(t.shape)} dtype "
                           f"{t.dtype}, expected a float [{S}, {S}]")
    want = torch.triu(torch.full((S, S), -math.inf), diagonal=1)
    want[:P, :P] = 0
    if not torch.equal(t.to(torch.float32), want):
        raise ConvertError("model_state_dict: causality_mask is not the mask the runtime builds "
                           f"(0 on and below the diagonal and in the {P}x{P} prefix block, -inf "
                           "above)")


def collect_tensors(sd, model):
    import torch
    specs = expected_specs(model)
    P, S = model["mlp_seq_len"], model["max_seq_len"]
    unknown = sorted(str(k) for k in sd if k not in specs and k != "causality_mask")
    if unknown:
        raise ConvertError(f"model_state_dict: unknown tensors {unknown[:10]}"
                           + (f" (+{len(unknown) - 10} more)" if len(unknown) > 10 else ""))
    out = {}
    for name, want in specs.items():
        got = shape(sd, name)
        if got != want:
            raise ConvertError(f"model_state_dict: tensor '{name}' has shape {got}, expected "
                               f"{want}")
        out[name] = sd[name]
    if "causality_mask" in sd:
        check_causality_mask(sd["causality_mask"], P, S)
        out["causality_mask"] = sd["causality_mask"]
    for name, t in out.items():
        dt = str(t.dtype).replace("torch.", "")
        if dt not in SAFETENSORS_DTYPES:
            raise ConvertError(f"model_state_dict: tensor '{name}' has dtype {t.dtype} (the "
                               "runtime reads float32, float16, bfloat16)")
        if not torch.isfinite(t).all() and name != "causality_mask":
            raise ConvertError(f"model_state_dict: tensor '{name}' has non-finite values")
    return out


def tokenize_vocab(nouns, tok, cmap, cmax):
    clip_ids, compact = [], []
    for i, noun in enumerate(nouns):
        if not isinstance(noun, str) or not noun.strip():
            raise ConvertError(f"target_nouns: valid noun {i} is {noun!r}, not a non-empty "
                               "string")
        ids = tok.encode(noun)
        seq = [cmap[t] for t in ids] + [0]
        bad = [t for t in ids if cmap[t] < 0]
        if bad:
            raise ConvertError(f"target_nouns: '{noun}' tokenizes to ids {bad} that "
                               f"target_config.compact_map does not know (is {tok.option} "
                               f"{tok.path} the model's tokenizer?)")
        if len(seq) > cmax:
            raise ConvertError(f"target_nouns: '{noun}' has {len(seq)} tokens with the end token, "
                               f"more than target_config.token_length = {cmax}")
        clip_ids.append(ids)
        compact.append(seq)
    return clip_ids, compact


# --------------------------------------------------------------------------------------------
# Output

def tensor_bytes(t):
    import torch
    t = t.detach().contiguous().cpu()
    if t.dtype == torch.bfloat16:
        return t.view(torch.int16).numpy().astype("<i2", copy=False).tobytes()
    np_dtype = {torch.float32: "<f4", torch.float16: "<f2"}[t.dtype]
    return t.numpy().astype(np_dtype, copy=False).tobytes()


def write_safetensors(path, tensors, metadata):
    header, blobs, offset = {"__metadata__": metadata}, [], 0
    for name in sorted(tensors):
        t = tensors[name]
        b = tensor_bytes(t)
        header[name] = {"dtype": SAFETENSORS_DTYPES[str(t.dtype).replace("torch.", "")],
                        "shape": list(t.shape), "data_offsets": [offset, offset + len(b)]}
        offset += len(b)
        blobs.append(b)
    h = json.dumps(header, separators=(",", ":")).encode("utf-8")
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(len(h).to_bytes(8, "little"))
        f.write(h)
        for b in blobs:
            f.write(b)


def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_tower_embed_dim(tower):
    """--tower-dir: a directory with visual.safetensors and a config.json holding an integer
    embed_dim, which is returned (checked before the checkpoint is loaded)."""
    if not os.path.isdir(tower):
        raise ConvertError(f"--tower-dir {tower}: not a directory")
    cfg_path = os.path.join(tower, "config.json")
    if not os.path.isfile(cfg_path):
        raise ConvertError(f"--tower-dir {tower}: missing config.json (a converted image tower "
                           "directory has config.json + visual.safetensors)")
    if not os.path.isfile(os.path.join(tower, "visual.safetensors")):
        raise ConvertError(f"--tower-dir {tower}: missing visual.safetensors")
    try:
        with open(cfg_path, encoding="utf-8") as f:
            tcfg = json.load(f)
    except (OSError, ValueError) as e:
        raise ConvertError(f"--tower-dir {cfg_path}: cannot read as JSON: {e}") from e
    e = tcfg.get("embed_dim") if isinstance(tcfg, dict) else None
    if type(e) is not int:
        raise ConvertError(f"--tower-dir {cfg_path}: embed_dim: expected an integer, got {e!r}")
    return e


def convert(a):
    tower_embed_dim = read_tower_embed_dim(a.tower_dir) if a.tower_dir else None
    ckpt = load_checkpoint(a.checkpoint, a.trust_pickle)
    path = a.checkpoint
    if not isinstance(ckpt, dict):
        raise ConvertError(f"{path}: expected a dict, got {type(ckpt).__name__} (not a NOVIC "
                           "checkpoint)")
    unknown = sorted(str(k) for k in ckpt if k not in TOP_LEVEL_MODEL | TOP_LEVEL_TRAIN)
    if unknown:
        raise ConvertError(f"{path}: unknown top-level keys {unknown} (a NOVIC checkpoint has "
                           f"{sorted(TOP_LEVEL_MODEL)} and training state)")
    cfg = require_dict(ckpt, "cfg_flat", path)
    tc = require_dict(ckpt, "target_config", path)
    dc = require_dict(ckpt, "data_config", path)
    sd = require_dict(ckpt, "model_state_dict", path)
    for key in ("target_nouns", "num_invalid_target_nouns"):
        if key not in ckpt:
            raise ConvertError(f"{path}: missing top-level key '{key}'")
    unknown = sorted(str(k) for k in dc if k not in DATA_CONFIG_KEYS)
    if unknown:
        raise ConvertError(f"data_config: unknown keys {unknown}")
    check_cfg(cfg, set(a.ignore_cfg_key))
    spec = cfg["embedder_spec"]
    siglip = isinstance(spec, str) and "siglip" in spec.lower()
    if siglip and not a.tokenizer_spm:
        raise ConvertError(f"cfg_flat.embedder_spec = {spec!r}: a SigLIP model's targets are "
                           "SentencePiece tokens: pass --tokenizer-spm (the model's spiece.model)")
    if a.tokenizer_spm and not siglip:
        raise ConvertError(f"cfg_flat.embedder_spec = {spec!r}: not a SigLIP model, its targets "
                           "are CLIP BPE tokens: pass --tokenizer-vocab, not --tokenizer-spm")
    tok = SigLipSpm(a.tokenizer_spm) if a.tokenizer_spm else ClipBpe(a.tokenizer_vocab)
    cmap, cunmap = check_target_config(tc, tok)
    model = derive_config(cfg, tc, sd)
    tensors = collect_tensors(sd, model)

    nouns_all, ninv = ckpt["target_nouns"], ckpt["num_invalid_target_nouns"]
    if not isinstance(nouns_all, (tuple, list)) or type(ninv) is not int \
            or not 0 <= ninv < len(nouns_all):
        raise ConvertError("target_nouns / num_invalid_target_nouns: expected a sequence of "
                           f"strings and an index into it (got {type(nouns_all).__name__} of "
                           f"length {len(nouns_all) if hasattr(nouns_all, '__len__') else '?'}, "
                           f"{ninv!r})")
    nouns = list(nouns_all[ninv:])
    clip_ids, compact = tokenize_vocab(nouns, tok, cmap, tc["token_length"])

    del model["vocab_size"]
    if a.tower_dir and tower_embed_dim != model["embed_dim"]:
        raise ConvertError(f"--tower-dir {os.path.join(a.tower_dir, 'config.json')}: embed_dim "
                           f"{tower_embed_dim} differs from the decoder's embed_dim "
                           f"{model['embed_dim']} (embed_mlp.mlp.0.weight of the checkpoint): "
                           "the tower does not belong to this decoder")
    config = {
        "source": {
            "checkpoint": os.path.basename(path),
            "converter": "tools/convert_novic_checkpoint.py",
            "embedder_spec": cfg["embedder_spec"],
            ("tokenizer_spm_sha256" if a.tokenizer_spm else "tokenizer_vocab_sha256"):
                sha256(tok.path),
            "ignored_cfg_keys": sorted(set(a.ignore_cfg_key) & set(cfg)),
        },
        "model": model,
        "target_config": {
            "vocab_size": tc["vocab_size"], "token_length": tc["token_length"],
            "start_token_id": None, "end_token_id": 0, "pad_token_id": 0, "compact_ids": True,
            "fixed_token_length": tc["fixed_token_length"], "use_masks": tc["use_masks"],
            "token_dtype": "torch.int64", "mask_dtype": "torch.bool",
            "compact_unmap": cunmap,
            "compact_map_nonneg": {str(i): c for i, c in enumerate(cmap) if c >= 0},
            "compact_map_len": len(cmap),
        },
        "vocab": {
            "target_nouns_in_checkpoint": list(nouns_all),
            "num_invalid_target_nouns": ninv,
            "nouns": nouns,
            ("token_ids" if a.tokenizer_spm else "clip_ids"): clip_ids,
            "compact_tokens": compact,
        },
        "files": {"safetensors": "model.safetensors"},
    }
    if a.tokenizer_spm:
        config["files"]["tokenizer_spm"] = SPM_FILE
        # What ClassTokenizer reads (component/classifier.hpp).
        config["tokenizer"] = {"type": "sentencepiece", "file": SPM_FILE, "clean": "canonicalize"}
    else:
        config["files"]["tokenizer_vocab"] = BPE_FILE
    if a.tower_dir:
        config["files"]["tower"] = "tower"
        config["source"]["tower_config_sha256"] = sha256(os.path.join(a.tower_dir, "config.json"))

    out = os.path.abspath(a.out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise ConvertError(f"--out {a.out}: exists and is not a directory")
    parent = os.path.dirname(out)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="." + os.path.basename(out) + ".tmp", dir=parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it 0700
        write_safetensors(os.path.join(tmp, "model.safetensors"), tensors,
                          {"format": "pt", "source": os.path.basename(path)})
        with open(os.path.join(tmp, "config.json"), "w", encoding="utf-8") as f:
            json.dump(config, f, indent=1, ensure_ascii=False)
            f.write("\n")
        shutil.copyfile(tok.path, os.path.join(tmp, SPM_FILE if a.tokenizer_spm else BPE_FILE))
        if a.tower_dir:
            shutil.copytree(a.tower_dir, os.path.join(tmp, "tower"))
        if not os.path.exists(out):
            os.rename(tmp, out)
        else:
            for name in os.listdir(tmp):
                dst = os.path.join(out, name)
                if os.path.isdir(dst) and not os.path.islink(dst):
                    shutil.rmtree(dst)  # an older tower/
                os.replace(os.path.join(tmp, name), dst)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return config


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="NOVIC .train or .model file")
    p.add_argument("--out", required=True, help="model directory to write")
    t = p.add_mutually_exclusive_group(required=True)
    t.add_argument("--tokenizer-vocab", metavar="FILE", default="",
                   help="CLIP BPE merges file (open_clip bpe_simple_vocab_16e6.txt.gz), used to "
                        "tokenize the target nouns of CLIP-BPE models (DFN5B); copied into the "
                        "directory")
    t.add_argument("--tokenizer-spm", metavar="FILE", default="",
                   help="SentencePiece model (spiece.model of HF timm/ViT-B-16-SigLIP) for SigLIP "
                        "models (NOVIC ta4); copied into the directory as " + "spiece.model")
    p.add_argument("--tower-dir", metavar="DIR", default="",
                   help="an already converted image tower directory (config.json + "
                        "visual.safetensors; its embed_dim must equal the decoder's): copied to "
                        "OUT/tower, making OUT a full classifier directory")
    p.add_argument("--ignore-cfg-key", action="append", default=[], metavar="KEY",
                   help="declare an unknown cfg_flat key irrelevant to the decoder (repeatable)")
    p.add_argument("--trust-pickle", action="store_true",
                   help="load with torch.load(weights_only=False): arbitrary globals allowed")
    a = p.parse_args(argv)
    try:
        c = convert(a)
    except ConvertError as e:
        print(f"convert_novic_checkpoint: {e}", file=sys.stderr)
        return 1
    m = c["model"]
    print(f"wrote {a.out}: F {m['embed_dim']}, H {m['hidden_dim']}, heads {m['num_heads']}, "
          f"layers {m['num_layers']}, FF {m['feedfwd_dim']}, P {m['mlp_seq_len']}, "
          f"V {c['target_config']['vocab_size']}, Cmax {c['target_config']['token_length']}, "
          f"{len(c['vocab']['nouns'])} nouns{', tower/' if a.tower_dir else ''}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
