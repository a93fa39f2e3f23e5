// cpu_features.cpp: CPUID/XGETBV detection and the ISA override.
#include "anomnovic/kernels/cpu_features.hpp"

#include <cpuid.h>

#include <cstdint>
#include <cstdlib>

namespace anomnovic::kernels {
namespace {

std::uint64_t xgetbv0() {
  std::uint32_t eax = 0, edx = 0;
  __asm__ volatile("xgetbv" : "=a"(eax), "=d"(edx) : "c"(0));
  return (static_cast<std::uint64_t>(edx) << 32) | eax;
}

CpuFeatures detect() {
  CpuFeatures f;
  unsigned a = 0, b = 0, c = 0, d = 0;
  if (!__get_cpuid(1, &a, &b, &c, &d)) return f;
  const bool osxsave = (c >> 27) & 1;
  const bool fma = (c >> 12) & 1;
  if (!osxsave) return f;
  const std::uint64_t xcr0 = xgetbv0();
  const bool ymm_state = (xcr0 & 0x6) == 0x6;
  const bool zmm_state = (xcr0 & 0xe6) == 0xe6;
  if (!__get_cpuid_count(7, 0, &a, &b, &c, &d)) return f;
  f.fma = fma && ymm_state;
  f.avx2 = ((b >> 5) & 1) && ymm_state;
  f.avx512f = ((b >> 16) & 1) && zmm_state;
  f.avx512dq = ((b >> 17) & 1) && zmm_state;
  f.avx512bw = ((b >> 30) & 1) && zmm_state;
  f.avx512vl = ((b >> 31) & 1) && zmm_state;
  if (__get_cpuid_count(7, 1, &a, &b, &c, &d)) f.avx512_bf16 = ((a >> 5) & 1) && zmm_state;
  return f;
}

}  // namespace

const CpuFeatures& cpu_features() noexcept {
  static const CpuFeatures features = detect();
  return features;
}

const char* to_string(Isa isa) noexcept {
  switch (isa) {
    case Isa::kScalar:
      return "scalar";
    case Isa::kAvx2:
      return "avx2";
    case Isa::kAvx512:
      return "avx512";
  }
  return "unknown";
}

bool parse_isa(std::string_view text, Isa* out) noexcept {
  for (Isa isa : kAllIsas) {
    if (text == to_string(isa)) {
      *out = isa;
      return true;
    }
  }
  return false;
}

bool isa_supported(Isa isa) noexcept {
  const CpuFeatures& f = cpu_features();
  switch (isa) {
    case Isa::kScalar:
      return true;
    case Isa::kAvx2:
      return f.avx2 && f.fma;
    case Isa::kAvx512:
      return f.avx512f && f.avx512bw && f.avx512dq && f.avx512vl && f.avx2 && f.fma;
  }
  return false;
}

Isa best_isa() noexcept {
  if (isa_supported(Isa::kAvx512)) return Isa::kAvx512;
  if (isa_supported(Isa::kAvx2)) return Isa::kAvx2;
  return Isa::kScalar;
}

bool resolve_isa(std::string_view requested, Isa* out, const char** error) noexcept {
  std::string_view want = requested;
  if (want.empty()) {
    const char* env = std::getenv("ANOMNOVIC_ISA");
    if (env != nullptr) want = env;
  }
  if (want.empty()) {
    *out = best_isa();
    return true;
  }
  Isa isa = Isa::kScalar;
  if (!parse_isa(want, &isa)) {
    if (error) *error = "unknown ISA (expected scalar, avx2 or avx512)";
    return false;
  }
  if (!isa_supported(isa)) {
    if (error) *error = "this CPU does not support the requested ISA";
    return false;
  }
  *out = isa;
  return true;
}

}  // namespace anomnovic::kernels
