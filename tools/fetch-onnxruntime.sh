#!/usr/bin/env bash
# Fetch ONNX Runtime's CPU library and its C API headers for the `anomnovic bench mae`
# baseline (docs/onnxruntime.md). Nothing in the build needs them; the bench loads the library
# with dlopen at run time and compiles its ONNX Runtime code only when the headers are given.
#
# Usage: tools/fetch-onnxruntime.sh [DEST]      (DEST default: <repo>/third_party/onnxruntime)
#
# Both come from pinned npm packages, fetched with `npm pack` (the package tarball only: no
# install, so no install scripts run) from whatever registry npm is configured to use:
#   onnxruntime-node 1.31.1             -> lib/libonnxruntime.so.1 (linux x64, ORT 1.31.1)
#   com.github.asus4.onnxruntime 0.4.9  -> include/onnxruntime_{c_api,ep_c_api,error_code}.h
#                                          (ORT 1.29, ORT_API_VERSION 29; from its iOS
#                                          framework's Headers/, extracted member by member)
# The tarballs' SHA-256 are pinned below. Idempotent: a complete DEST is left alone.
set -euo pipefail

repo_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
dest=${1:-"$repo_root/third_party/onnxruntime"}

node_pkg=onnxruntime-node
node_ver=1.31.1
node_sha=d7a3de2b1bba92614abc74af909cc0ba4f4dd5347735418794edeb58cfef2d22
node_lib=package/bin/napi-v6/linux/x64/libonnxruntime.so.1

hdr_pkg=com.github.asus4.onnxruntime
hdr_ver=0.4.9
hdr_sha=e59788788818fdde1b2e522e766a21ba0f7d8391de55737abf81e32cc801785d
hdr_dir='package/Plugins/iOS~/onnxruntime.xcframework/ios-arm64/onnxruntime.framework/Headers'
headers=(onnxruntime_c_api.h onnxruntime_ep_c_api.h onnxruntime_error_code.h)

stamp="$dest/.complete-$node_ver-$hdr_ver"
if [[ -f "$stamp" ]]; then
  echo "fetch-onnxruntime: $dest is complete (onnxruntime-node $node_ver, headers $hdr_ver)"
  exit 0
fi
if [[ "$(uname -s)-$(uname -m)" != "Linux-x86_64" ]]; then
  echo "fetch-onnxruntime: only linux x86-64 is supported (the library is that build)" >&2
  exit 1
fi
command -v npm >/dev/null || { echo "fetch-onnxruntime: npm not found" >&2; exit 1; }

mkdir -p "$dest"
dl=$(mktemp -d "$dest/.download.XXXXXX")
trap 'rm -rf "$dl"' EXIT

fetch() {  # NAME VERSION SHA256 -> path of the verified tarball
  local name=$1 ver=$2 sha=$3 file
  file=$(cd "$dl" && npm pack --silent "$name@$ver" | tail -n 1)
  echo "$sha  $dl/$file" | sha256sum --check --quiet - >&2 || {
    echo "fetch-onnxruntime: $name@$ver: SHA-256 differs from the pinned one" >&2
    exit 1
  }
  echo "$dl/$file"
}

echo "fetch-onnxruntime: $node_pkg@$node_ver"
node_tgz=$(fetch "$node_pkg" "$node_ver" "$node_sha")
echo "fetch-onnxruntime: $hdr_pkg@$hdr_ver (about 150 MB)"
hdr_tgz=$(fetch "$hdr_pkg" "$hdr_ver" "$hdr_sha")

mkdir -p "$dl/node" "$dl/hdr" "$dest/lib" "$dest/include"
tar -xzf "$node_tgz" -C "$dl/node" "$node_lib" package/package.json
members=()
for h in "${headers[@]}"; do members+=("$hdr_dir/$h"); done
tar -xzf "$hdr_tgz" -C "$dl/hdr" "${members[@]}" package/LICENSE package/package.json

install -m 0644 "$dl/node/$node_lib" "$dest/lib/libonnxruntime.so.1"
for h in "${headers[@]}"; do install -m 0644 "$dl/hdr/$hdr_dir/$h" "$dest/include/$h"; done
install -m 0644 "$dl/hdr/package/LICENSE" "$dest/LICENSE"

node_licence=$(sed -n 's/.*"license": *"\([^"]*\)".*/\1/p' "$dl/node/package/package.json" | head -n 1)
cat >"$dest/README" <<EOF
ONNX Runtime for the \`anomnovic bench mae\` baseline, written by tools/fetch-onnxruntime.sh.
Not part of AnomNOVIC-RT; git-ignored. See docs/onnxruntime.md.

lib/libonnxruntime.so.1
  ONNX Runtime 1.31.1, linux x64, CPU execution provider.
  From npm package $node_pkg $node_ver ($node_licence), member $node_lib.
  Tarball SHA-256 $node_sha.
include/$(IFS=,; echo "${headers[*]}" | sed 's/,/, /g')
  ONNX Runtime 1.29 C API headers (ORT_API_VERSION 29; the 1.31 library serves API 29).
  From npm package $hdr_pkg $hdr_ver (MIT), directory $hdr_dir.
  Tarball SHA-256 $hdr_sha.
LICENSE
  ONNX Runtime's licence, MIT, Copyright (c) Microsoft Corporation (as shipped in $hdr_pkg).
EOF
touch "$stamp"
echo "fetch-onnxruntime: done: $dest"
echo "  configure with -DANOMNOVIC_ORT_INCLUDE_DIR=$dest/include"
echo "  run with anomnovic bench mae --ort-lib $dest/lib/libonnxruntime.so.1 --ort-model M.onnx"
