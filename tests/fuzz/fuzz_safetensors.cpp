// libFuzzer target for SafeTensors::open() and everything it accepts: the input bytes are a
// whole file (u64 header length + JSON header + data). Built only with clang and
// -DANOMNOVIC_BUILD_FUZZ=ON; run e.g. `fuzz_safetensors -max_total_time=60 corpus/`.
// A crash, a sanitizer report or a read outside the mapping is a bug; Errors are expected.
#include <sys/mman.h>
#include <unistd.h>

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "anomnovic/runtime/safetensors.hpp"

using anomnovic::runtime::check_tensors;
using anomnovic::runtime::SafeTensors;
using anomnovic::runtime::TensorSpec;

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  // An anonymous in-memory file, opened through /proc like any path.
  const int fd = memfd_create("fuzz_safetensors", MFD_CLOEXEC);
  if (fd < 0) return 0;
  std::size_t done = 0;
  while (done < size) {
    const ssize_t n = write(fd, data + done, size - done);
    if (n <= 0) break;
    done += static_cast<std::size_t>(n);
  }
  const std::string path = "/proc/self/fd/" + std::to_string(fd);
  auto st = SafeTensors::open(path);
  if (st) {
    std::vector<float> out;
    for (const auto& t : st->tensors()) {
      // open() guarantees numel * dtype_size <= the file size, so this stays small.
      if (t.numel() < 0) __builtin_trap();
      out.resize(static_cast<std::size_t>(t.numel()));
      (void)st->read_f32(t, out.data());
      const auto bytes = st->bytes(t);
      volatile std::uint8_t sink = 0;
      for (const std::byte b : bytes) sink = sink ^ static_cast<std::uint8_t>(b);
      (void)sink;
    }
    const std::vector<TensorSpec> spec = {{"a", {2}}, {"b", {1, 3}}};
    (void)check_tensors(*st, spec);
  }
  close(fd);
  return 0;
}
