// file_io_internal.hpp: small POSIX file helpers shared by safetensors.cpp and npy.cpp
// (configure-time only). Not installed; not part of the public API.
//
// AtomicFileWriter writes to path + ".tmp" and renames it over path on commit(); if it is
// destroyed without a successful commit() the temporary file is removed, so a failed write
// leaves nothing behind. Every Error names the file and the errno text.
#pragma once

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstddef>
#include <cstdint>
#include <string>
#include <system_error>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::runtime::detail {

inline std::string errno_text(int e) {
  return std::error_code(e, std::generic_category()).message();
}

// Reads exactly n bytes at offset; an Error on a short read or an I/O error.
inline Result pread_exact(int fd, const std::string& path, void* dst, std::size_t n,
                          std::uint64_t offset) {
  auto* p = static_cast<unsigned char*>(dst);
  while (n > 0) {
    const ssize_t got = ::pread(fd, p, n, static_cast<off_t>(offset));
    if (got < 0) {
      if (errno == EINTR) continue;
      return make_error(Status::kIoError, path + ": read failed: " + errno_text(errno));
    }
    if (got == 0) {
      return make_error(Status::kIoError, path + ": unexpected end of file while reading");
    }
    p += got;
    n -= static_cast<std::size_t>(got);
    offset += static_cast<std::uint64_t>(got);
  }
  return {};
}

// Owns a read-only file descriptor.
class FileDescriptor {
 public:
  FileDescriptor() = default;
  explicit FileDescriptor(int fd) : fd_(fd) {}
  FileDescriptor(const FileDescriptor&) = delete;
  FileDescriptor& operator=(const FileDescriptor&) = delete;
  ~FileDescriptor() {
    if (fd_ >= 0) ::close(fd_);
  }
  int get() const noexcept { return fd_; }
  void reset(int fd) noexcept {
    if (fd_ >= 0) ::close(fd_);
    fd_ = fd;
  }

 private:
  int fd_ = -1;
};

// Opens path read-only and returns its size via *size; ENOENT is kNotFound, other failures
// kIoError, a directory or device kIoError.
inline Result open_regular_file(const std::string& path, FileDescriptor* fd_out,
                                std::uint64_t* size) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) {
    const int e = errno;
    return make_error(e == ENOENT ? Status::kNotFound : Status::kIoError,
                      path + ": cannot open: " + errno_text(e));
  }
  fd_out->reset(fd);
  struct stat sb {};
  if (::fstat(fd, &sb) != 0) {
    return make_error(Status::kIoError, path + ": cannot stat: " + errno_text(errno));
  }
  if (!S_ISREG(sb.st_mode)) {
    return make_error(Status::kIoError, path + ": not a regular file");
  }
  *size = static_cast<std::uint64_t>(sb.st_size);
  return {};
}

class AtomicFileWriter {
 public:
  AtomicFileWriter() = default;
  AtomicFileWriter(const AtomicFileWriter&) = delete;
  AtomicFileWriter& operator=(const AtomicFileWriter&) = delete;
  ~AtomicFileWriter() { abandon(); }

  Result open(const std::string& path) {
    abandon();
    path_ = path;
    tmp_ = path + ".tmp";
    fd_ = ::open(tmp_.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
    if (fd_ < 0) {
      return make_error(Status::kIoError,
                        path_ + ": cannot create " + tmp_ + ": " + errno_text(errno));
    }
    return {};
  }

  Result write(const void* data, std::size_t n) {
    const auto* p = static_cast<const unsigned char*>(data);
    while (n > 0) {
      const ssize_t put = ::write(fd_, p, n);
      if (put < 0) {
        if (errno == EINTR) continue;
        return make_error(Status::kIoError,
                          path_ + ": write to " + tmp_ + " failed: " + errno_text(errno));
      }
      p += put;
      n -= static_cast<std::size_t>(put);
    }
    return {};
  }

  // fsync, close, rename over the final path.
  Result commit() {
    if (::fsync(fd_) != 0) {
      return make_error(Status::kIoError,
                        path_ + ": fsync of " + tmp_ + " failed: " + errno_text(errno));
    }
    const int fd = fd_;
    fd_ = -1;
    if (::close(fd) != 0) {
      const int e = errno;
      ::unlink(tmp_.c_str());
      tmp_.clear();
      return make_error(Status::kIoError,
                        path_ + ": close of temporary file failed: " + errno_text(e));
    }
    if (::rename(tmp_.c_str(), path_.c_str()) != 0) {
      const int e = errno;
      ::unlink(tmp_.c_str());
      tmp_.clear();
      return make_error(Status::kIoError,
                        path_ + ": cannot rename " + tmp_ + " to it: " + errno_text(e));
    }
    tmp_.clear();
    return {};
  }

 private:
  void abandon() noexcept {
    if (fd_ >= 0) {
      ::close(fd_);
      fd_ = -1;
    }
    if (!tmp_.empty()) {
      ::unlink(tmp_.c_str());
      tmp_.clear();
    }
  }

  std::string path_;
  std::string tmp_;
  int fd_ = -1;
};

// "[2304, 768]"
template <class Range>
std::string shape_to_string(const Range& shape) {
  std::string s = "[";
  bool first = true;
  for (const auto d : shape) {
    if (!first) s += ", ";
    first = false;
    s += std::to_string(d);
  }
  s += "]";
  return s;
}

// Quotes a name for a message, capping very long (hostile) names at 200 bytes.
inline std::string quote_name(const std::string& name) {
  constexpr std::size_t kMax = 200;
  if (name.size() <= kMax) return "'" + name + "'";
  return "'" + name.substr(0, kMax) + "...' (" + std::to_string(name.size()) + " bytes)";
}

}  // namespace anomnovic::runtime::detail
