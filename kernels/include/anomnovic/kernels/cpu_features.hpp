// cpu_features.hpp: which instruction sets this CPU has, and which one we run.
//
// The ISA is chosen once at start-up: the best the CPU supports, unless overridden
// by a flag (resolve_isa("avx2")) or by the environment variable ANOMNOVIC_ISA
// (scalar | avx2 | avx512). Overrides let every path be tested on one machine.
#pragma once

#include <string_view>

namespace anomnovic::kernels {

enum class Isa : int {
  kScalar = 0,  // portable C++ reference, no intrinsics
  kAvx2 = 1,    // AVX2 + FMA (x86-64-v3)
  kAvx512 = 2,  // AVX-512 F/BW/DQ/VL (x86-64-v4)
};

inline constexpr Isa kAllIsas[] = {Isa::kScalar, Isa::kAvx2, Isa::kAvx512};

struct CpuFeatures {
  bool avx2 = false;
  bool fma = false;
  bool avx512f = false;
  bool avx512bw = false;
  bool avx512dq = false;
  bool avx512vl = false;
  bool avx512_bf16 = false;
};

// Detected once (CPUID + XGETBV: the OS must have enabled the register state).
const CpuFeatures& cpu_features() noexcept;

const char* to_string(Isa isa) noexcept;
// "scalar", "avx2", "avx512" -> Isa. Returns false for anything else.
bool parse_isa(std::string_view text, Isa* out) noexcept;
bool isa_supported(Isa isa) noexcept;
Isa best_isa() noexcept;

// The ISA to run: `requested` (a flag value) if non-empty, else $ANOMNOVIC_ISA if set,
// else best_isa(). Returns false and writes a message to *error if the request names an
// unknown ISA or one this CPU lacks.
bool resolve_isa(std::string_view requested, Isa* out, const char** error) noexcept;

}  // namespace anomnovic::kernels
