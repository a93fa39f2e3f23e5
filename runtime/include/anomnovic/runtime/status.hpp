// status.hpp: set-up failures as values (iceoryx style): Status codes, an Error with a
// message that names the problem (file, field, expected vs got), and Expected<T>.
//
//   Expected<SafeTensors> st = SafeTensors::open(path);
//   if (!st) { std::fprintf(stderr, "%s\n", st.error().message.c_str()); return 1; }
//   use(*st);
//
// Used at configure time only; the per-frame path never builds an Error.
#pragma once

#include <string>
#include <utility>
#include <variant>

namespace anomnovic::runtime {

enum class Status : int {
  kOk = 0,
  kInvalidArgument,
  kIoError,
  kParseError,     // malformed file content (header, JSON)
  kNotFound,       // missing tensor / file / field
  kUnexpected,     // present but not expected (extra tensor, unknown field)
  kShapeMismatch,  // tensor shape differs from the model config
  kDTypeMismatch,  // tensor dtype not accepted
  kOutOfRange,     // offsets or sizes outside the file / limits
  kUnsupported,    // valid but not supported by this build or CPU
  kArenaTooSmall,
  kInternal,
};

const char* to_string(Status s) noexcept;

struct Error {
  Status code = Status::kInternal;
  std::string message;
};

template <class T>
class [[nodiscard]] Expected {
 public:
  Expected(T value) : v_(std::move(value)) {}      // NOLINT: implicit by design
  Expected(Error error) : v_(std::move(error)) {}  // NOLINT
  explicit operator bool() const noexcept { return v_.index() == 0; }
  bool has_value() const noexcept { return v_.index() == 0; }
  T& value() & { return std::get<0>(v_); }
  const T& value() const& { return std::get<0>(v_); }
  T&& value() && { return std::get<0>(std::move(v_)); }
  T& operator*() & { return value(); }
  const T& operator*() const& { return value(); }
  T* operator->() { return &value(); }
  const T* operator->() const { return &value(); }
  const Error& error() const { return std::get<1>(v_); }

 private:
  std::variant<T, Error> v_;
};

// Expected<void>: ok, or an Error.
class [[nodiscard]] Result {
 public:
  Result() = default;
  Result(Error error) : ok_(false), error_(std::move(error)) {}  // NOLINT
  explicit operator bool() const noexcept { return ok_; }
  bool ok() const noexcept { return ok_; }
  const Error& error() const { return error_; }

 private:
  bool ok_ = true;
  Error error_;
};

inline Error make_error(Status code, std::string message) {
  return Error{code, std::move(message)};
}

}  // namespace anomnovic::runtime
