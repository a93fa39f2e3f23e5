// bench_mae.hpp: `anomnovic bench mae`: MAE forward latency on our runtime next to libtorch
// on the same weights and thread count, in the same run (interleaved blocks of runs).
#pragma once

namespace anomnovic::bench {
int bench_mae_main(int argc, char** argv);
}
