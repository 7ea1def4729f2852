// Worker threads for diffphong's FFI kernels (_zbuffer.cc, _visibility.cc).
#ifndef DIFFPHONG_THREADS_H_
#define DIFFPHONG_THREADS_H_

#include <atomic>
#include <new>
#include <string>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace diffphong {

// Runs work(0) .. work(n - 1) on n threads; work whose thread cannot be started runs on this
// one, which changes nothing in the result since the work is shared out by index or counter.
// An exception never leaves a thread (that would terminate the process): it comes back as
// an error naming `what`, after every thread has been joined.
template <typename Fn>
xla::ffi::Error parallel(int n, const Fn& work, const char* what) {
  std::atomic<int> failed{0};  // 1: out of memory, 2: anything else
  const auto guarded = [&](int t) noexcept {
    try {
      work(t);
    } catch (const std::bad_alloc&) {
      failed.store(1);
    } catch (...) {
      failed.store(2);
    }
  };
  std::vector<std::thread> pool;
  int started = 1;
  try {
    pool.reserve(n - 1);  // so that emplace_back cannot reallocate (and throw) mid-way
    for (; started < n; ++started) pool.emplace_back(guarded, started);
  } catch (...) {  // no thread to be had (system_error) or no memory for one
  }
  guarded(0);
  for (int t = started; t < n; ++t) guarded(t);
  for (auto& th : pool) th.join();
  if (failed.load() == 1) return xla::ffi::Error(xla::ffi::ErrorCode::kResourceExhausted, std::string(what) + ": out of memory");
  if (failed.load() == 2) return xla::ffi::Error::Internal(std::string(what) + ": a worker thread failed");
  return xla::ffi::Error::Success();
}

}  // namespace diffphong

#endif  // DIFFPHONG_THREADS_H_
