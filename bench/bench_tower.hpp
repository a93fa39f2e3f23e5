// bench_tower.hpp: `anomnovic bench tower`: per-crop time of the CLIP image towers (SigLIP
// ViT-B/16, DFN5B ViT-H/14-378) at several batch sizes, ours next to the libtorch reference
// (training/torch_clip.hpp) on the same seeded random weights, interleaved; `--decoder`: the
// NOVIC decoder's beam search per crop at the released size.
#pragma once

namespace anomnovic::bench {
int bench_tower_main(int argc, char** argv);
}
