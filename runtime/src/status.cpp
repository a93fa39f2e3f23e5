// status.cpp: names of the Status codes, as written in the enum without the leading 'k'.
#include "anomnovic/runtime/status.hpp"

namespace anomnovic::runtime {

const char* to_string(Status s) noexcept {
  switch (s) {
    case Status::kOk:
      return "Ok";
    case Status::kInvalidArgument:
      return "InvalidArgument";
    case Status::kIoError:
      return "IoError";
    case Status::kParseError:
      return "ParseError";
    case Status::kNotFound:
      return "NotFound";
    case Status::kUnexpected:
      return "Unexpected";
    case Status::kShapeMismatch:
      return "ShapeMismatch";
    case Status::kDTypeMismatch:
      return "DTypeMismatch";
    case Status::kOutOfRange:
      return "OutOfRange";
    case Status::kUnsupported:
      return "Unsupported";
    case Status::kArenaTooSmall:
      return "ArenaTooSmall";
    case Status::kInternal:
      return "Internal";
  }
  return "Unknown";
}

}  // namespace anomnovic::runtime
