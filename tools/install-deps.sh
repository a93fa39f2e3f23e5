#!/usr/bin/env bash
# Installs every Debian 12 package the build, the tests and the benchmarks need.
# Idempotent; run as root or with sudo available.
set -euo pipefail
packages=(
  build-essential cmake ninja-build pkg-config git
  libgtest-dev libgmock-dev libbenchmark-dev
  nlohmann-json3-dev libcli11-dev libeigen3-dev libopenblas-dev
  libopencv-dev
  wordnet-base   # WordNet 3.0 data.noun: synonym noun matching of `anomnovic eval --wordnet`
  zlib1g-dev libicu-dev   # BPE tokenizer: gzip merges file, Unicode normalisation/classes
  libsentencepiece-dev python3-sentencepiece   # SigLIP (NOVIC ta4) class lists; converter
  libtorch-dev   # reference tests and the bench baseline only; the runtime never links it
  libxgboost-dev   # anomnovic-train localize: the learned pool score's boosted trees (training only)
  python3-torch python3-numpy   # tools/convert_mae_checkpoint.py (MAE training checkpoint -> model dir)
  clang-format
  libfastrtps-dev fastddsgen   # DDS: Fast DDS 2.9 and the IDL code generator (ANOMNOVIC_WITH_DDS)
  libyaml-cpp-dev   # the DDS component's YAML config (anomnovic run --config)
  cyclonedds-dev cyclonedds-tools   # CycloneDDS interop test peer: libddsc and idlc (test_dds_cyclone)
  python3-pil unzip   # tools/fetch_data.sh: WebP/JPEG/PNG conversion (/usr/bin/python3), .sh3f zips
  python3-jsonschema   # test_bench_pipeline: bench JSON reports against bench/schema/*.schema.json
)
# tools/fetch_data.sh runs `npm pack`; keep an npm that is already there (e.g. from a nodejs build).
command -v npm >/dev/null || packages+=(npm)
sudo=""
if [ "$(id -u)" -ne 0 ]; then sudo="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  $sudo apt-get update -q
  $sudo apt-get install -y -q --no-install-recommends "${missing[@]}"
fi
