#!/usr/bin/env python3
"""WordNet-derived object-noun list for the demo classifier's guide (anomnovic-train classifier
--nouns). Reads the WordNet 3.0 database files (Debian package wordnet-base: data.noun,
index.noun) and writes one noun per line, sorted:

  the lemmas of every synset under the roots (hyponym closure, '~' pointers; instance
  hyponyms '~i' = proper names are not followed), default roots artifact#1, food#1, food#2,
  kept if: all lower-case ASCII letters, spaces, hyphens or apostrophes ('_' -> ' '), at most
  --max-words words, and (with --min-tagged 1, the default) the lemma has at least that many
  sense-tagged occurrences in WordNet's index (tagsense_cnt: a common word).

  python3 tools/make_noun_list.py --wordnet-dir DIR --out nouns.txt
"""
import argparse
import os
import re
import sys


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--wordnet-dir", required=True, help="folder with data.noun and index.noun")
    ap.add_argument("--out", required=True)
    ap.add_argument("--root", action="append", default=None,
                    help="root as lemma#sense (default: artifact#1, food#1, food#2)")
    ap.add_argument("--max-words", type=int, default=3)
    ap.add_argument("--min-tagged", type=int, default=1)
    a = ap.parse_args()
    roots = a.root or ["artifact#1", "food#1", "food#2"]
    index, tagged = {}, {}
    ipath = os.path.join(a.wordnet_dir, "index.noun")
    dpath = os.path.join(a.wordnet_dir, "data.noun")
    for p in (ipath, dpath):
        if not os.path.isfile(p):
            sys.exit(f"make_noun_list: {p}: missing (install the Debian package wordnet-base)")
    with open(ipath, encoding="latin-1") as f:
        for line in f:
            if line.startswith(" "):
                continue
            t = line.split()
            p_cnt = int(t[3])
            tagged[t[0]] = int(t[5 + p_cnt])
            index[t[0]] = t[6 + p_cnt:]
    syn = {}
    with open(dpath, encoding="latin-1") as f:
        for line in f:
            if line.startswith(" "):
                continue
            t = line.split(" | ")[0].split()
            off, w_cnt = t[0], int(t[3], 16)
            words = [t[4 + 2 * i] for i in range(w_cnt)]
            k = 4 + 2 * w_cnt
            p_cnt = int(t[k])
            hypo = [t[k + 1 + 4 * i + 1] for i in range(p_cnt) if t[k + 1 + 4 * i] == "~"]
            syn[off] = (words, hypo)
    todo = []
    for r in roots:
        lemma, _, sense = r.partition("#")
        offs = index.get(lemma)
        if offs is None or not sense.isdigit() or not 1 <= int(sense) <= len(offs):
            sys.exit(f"make_noun_list: --root {r}: no such noun sense in {ipath}")
        todo.append(offs[int(sense) - 1])
    seen, nouns = set(), set()
    ok = re.compile(r"^[a-z][a-z '\-]*[a-z]$")
    while todo:
        o = todo.pop()
        if o in seen:
            continue
        seen.add(o)
        words, hypo = syn[o]
        todo.extend(hypo)
        for w in words:
            w = re.sub(r"\(.*\)$", "", w)  # adjective markers like (a)
            key = w.lower()
            n = w.replace("_", " ")
            if not ok.match(n) or len(n.split()) > a.max_words:
                continue
            if tagged.get(key, 0) < a.min_tagged:
                continue
            nouns.add(n)
    with open(a.out, "w", encoding="utf-8") as f:
        for n in sorted(nouns):
            f.write(n + "\n")
    print(f"make_noun_list: {len(nouns)} nouns from {len(seen)} synsets under "
          f"{', '.join(roots)} -> {a.out}")


if __name__ == "__main__":
    main()
