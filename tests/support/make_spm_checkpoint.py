#!/usr/bin/env python3
"""A SigLIP-style (NOVIC ta4-like) NOVIC checkpoint for test_novic_convert_spm.

    make_spm_checkpoint.py FIXTURE.model OUTDIR

The released ta4 checkpoint and its SentencePiece model (HF timm/ViT-B-16-SigLIP spiece.model)
cannot be downloaded here, so this builds the same structure from the shared novic-decoder
fixture (a NOVIC-format checkpoint with CLIP-BPE targets):
  OUTDIR/spiece.model      a SentencePiece unigram model trained on the fixture's nouns (after
                           open_clip's canonicalize clean) with T5/SigLIP ids: pad 0, eos 1,
                           unk 2, no bos
  OUTDIR/spm.model         the checkpoint: the fixture's cfg_flat with embedder_spec
                           openclip:timm/ViT-B-16-SigLIP, its decoder tensors except
                           logits_linear.weight (seeded random rows for the new vocabulary), and
                           target_config / target_nouns rebuilt as NOVIC's
                           Embedder.create_target_config does for an HF tokenizer without a
                           start token: token set of the tokenized nouns minus end and pad,
                           compact_unmap = [pad] + sorted(set), compact_map[pad] =
                           compact_map[eos] = 0
  OUTDIR/expected.json     nouns, their SentencePiece ids (no eos) and compact sequences, and
                           extra class-name variants with their ids
  OUTDIR/spiece_other.model  a second model with a different vocabulary size (error test)
Nouns whose sequences exceed the fixture's token_length are left out of the target nouns.
"""

import html
import json
import os
import string
import sys

import sentencepiece as spm
import torch


def canonicalize(text):
    # open_clip tokenizer.py: basic_clean (ftfy.fix_text; html.unescape twice; strip) then
    # canonicalize_text. The nouns here are plain ASCII, on which ftfy.fix_text is the identity.
    text = html.unescape(html.unescape(text)).strip()
    text = text.replace("_", " ").translate(str.maketrans("", "", string.punctuation))
    return " ".join(text.lower().split())


def train(sentences, prefix, vocab_size):
    spm.SentencePieceTrainer.Train(
        sentence_iterator=iter(sentences), model_prefix=prefix, model_type="unigram",
        vocab_size=vocab_size, hard_vocab_limit=False, character_coverage=1.0,
        pad_id=0, eos_id=1, unk_id=2, bos_id=-1, num_threads=1, minloglevel=2)


def main():
    fixture, out = sys.argv[1], sys.argv[2]
    os.makedirs(out, exist_ok=True)
    ck = torch.load(fixture, map_location="cpu")
    nouns_all = list(ck["target_nouns"][ck["num_invalid_target_nouns"]:])
    text = [canonicalize(n) for n in nouns_all]
    train(text * 4, os.path.join(out, "spiece"), 160)
    train(text * 4, os.path.join(out, "spiece_other"), 120)
    sp = spm.SentencePieceProcessor()
    sp.Load(os.path.join(out, "spiece.model"))
    pad, eos = sp.pad_id(), sp.eos_id()
    cmax = ck["target_config"]["token_length"]

    nouns, ids = [], []
    for n in nouns_all:
        t = list(sp.EncodeAsIds(canonicalize(n)))
        if 1 <= len(t) <= cmax - 1:
            nouns.append(n)
            ids.append(t)
    used = sorted({i for t in ids for i in t} - {pad, eos})
    unmap = [pad] + used
    V = len(unmap)
    cmap = torch.full((sp.GetPieceSize(),), -1, dtype=torch.int64)
    cmap[torch.tensor(used)] = torch.arange(1, V)
    cmap[pad] = 0
    cmap[eos] = 0
    tc = dict(ck["target_config"])
    tc["vocab_size"] = V
    tc["compact_map"] = cmap
    tc["compact_unmap"] = torch.tensor(unmap, dtype=torch.int64)
    sd = dict(ck["model_state_dict"])
    w = sd["logits_linear.weight"]
    g = torch.Generator().manual_seed(7)
    sd["logits_linear.weight"] = (torch.randn(V, w.shape[1], generator=g) * w.std()).to(w.dtype)
    cfg = dict(ck["cfg_flat"])
    cfg["embedder_spec"] = "openclip:timm/ViT-B-16-SigLIP"
    ck2 = dict(ck)
    ck2.update(cfg_flat=cfg, target_config=tc, model_state_dict=sd,
               target_nouns=tuple([""] + nouns), num_invalid_target_nouns=1)
    torch.save(ck2, os.path.join(out, "spm.model"))

    variants = [f"  {n.upper()}!! " for n in nouns[:5]] + [n.replace(" ", "_") for n in nouns[:5]]
    variants += ["Jack-o'-Lantern_(toy)", "&amp;" + nouns[0]]
    expected = {
        "nouns": nouns,
        "ids": ids,
        "compact": [[int(cmap[i]) for i in t] + [0] for t in ids],
        "variants": variants,
        "variant_ids": [list(sp.EncodeAsIds(canonicalize(v))) for v in variants],
        "variant_clean": [canonicalize(v) for v in variants],
        "vocab_size": sp.GetPieceSize(),
        "pad_id": pad,
        "eos_id": eos,
    }
    with open(os.path.join(out, "expected.json"), "w", encoding="utf-8") as f:
        json.dump(expected, f, indent=1)
    print(f"{len(nouns)} nouns, V {V}, spm vocab {sp.GetPieceSize()}")


if __name__ == "__main__":
    main()
