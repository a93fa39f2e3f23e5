#!/usr/bin/env python3
"""Where class-agnostic AP goes: every GT box and every detection put in one class.

  tools/box_breakdown.py --gt SET/gt.json --dets dets.json [--json out.json]

--dets is `anomnovic detect`'s output; its image ids are mapped to the GT's through the file
names in <dets>.images.json (written next to it by detect). Categories:

GT objects, by the detections of their image:
  hit       some detection has IoU >= 0.5 with it
  merged    not hit, and a detection covers >= 70 % of its box (a larger box that fused it with
            neighbours, or a loose one)
  fragment  not hit, and the best coverage is 20-70 % (a detection of a part)
  missed    the rest
Detections, by the GT objects of their image:
  match     IoU >= 0.5 with some object
  partial   best IoU in [0.05, 0.5)
  spurious  IoU < 0.05 with every object (table edges, shadows, the arm, noise)
Coverage = intersection / GT box area. Scores are ignored: this counts boxes, AP ranks them.
Standard library only.
"""
import argparse
import collections
import json
import os
import sys


def iou(a, b):
    w = min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0])
    h = min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1])
    if w <= 0 or h <= 0:
        return 0.0
    inter = w * h
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


def coverage(g, d):
    w = min(g[0] + g[2], d[0] + d[2]) - max(g[0], d[0])
    h = min(g[1] + g[3], d[1] + d[3]) - max(g[1], d[1])
    area = g[2] * g[3]
    return 0.0 if w <= 0 or h <= 0 or area <= 0 else w * h / area


def load(path, what):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        sys.exit(f"box_breakdown: {what} {path}: {e}")


def breakdown(gt, dets, images):
    by_name = {os.path.basename(im["file_name"]): im["id"] for im in gt["images"]}
    det_to_gt = {}
    for im in images:
        name = os.path.basename(im["file_name"])
        if name not in by_name:
            sys.exit(f"box_breakdown: detections image '{name}' is not in the GT")
        det_to_gt[im["id"]] = by_name[name]
    gts = collections.defaultdict(list)
    for a in gt["annotations"]:
        gts[a["image_id"]].append(a["bbox"])
    ds = collections.defaultdict(list)
    for d in dets:
        if d["image_id"] not in det_to_gt:
            sys.exit(f"box_breakdown: detection image_id {d['image_id']} is not in the images list")
        ds[det_to_gt[d["image_id"]]].append(d["bbox"])
    objects = collections.Counter({"hit": 0, "merged": 0, "fragment": 0, "missed": 0})
    for image, boxes in gts.items():
        for g in boxes:
            best = max((iou(g, d) for d in ds[image]), default=0.0)
            cov = max((coverage(g, d) for d in ds[image]), default=0.0)
            if best >= 0.5:
                objects["hit"] += 1
            elif cov >= 0.7:
                objects["merged"] += 1
            elif cov >= 0.2:
                objects["fragment"] += 1
            else:
                objects["missed"] += 1
    detections = collections.Counter({"match": 0, "partial": 0, "spurious": 0})
    for image, boxes in ds.items():
        for d in boxes:
            best = max((iou(g, d) for g in gts[image]), default=0.0)
            key = "match" if best >= 0.5 else "partial" if best >= 0.05 else "spurious"
            detections[key] += 1
    return {"objects": dict(objects), "detections": dict(detections)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--gt", required=True, help="COCO ground truth (anomnovic-train workspace)")
    ap.add_argument("--dets", required=True, help="anomnovic detect output (with .images.json)")
    ap.add_argument("--json", help="write the counts as JSON")
    a = ap.parse_args()
    gt = load(a.gt, "--gt")
    dets = load(a.dets, "--dets")
    base = a.dets[:-5] if a.dets.endswith(".json") else a.dets
    images = load(base + ".images.json", "images list")["images"]
    r = breakdown(gt, dets, images)
    for side in ("objects", "detections"):
        total = sum(r[side].values())
        parts = ", ".join(f"{k} {v} ({v / total:.0%})" if total else f"{k} 0"
                          for k, v in r[side].items())
        print(f"{side} {total}: {parts}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(r, f, indent=1)
            f.write("\n")


if __name__ == "__main__":
    main()
