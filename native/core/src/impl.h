// Internal to the core: the loops, compiled once per instruction set (kernels_isa.cpp is
// built as rectonnx::generic with the baseline flags and as rectonnx::avx2 with -mavx2 -mfma)
// and chosen at run time by isa().
#pragma once

#include <algorithm>
#include <exception>
#include <memory>
#include <mutex>
#include <new>

#include "rectonnx/kernels.h"

namespace rectonnx {

struct ConvArgs {
  const Geometry* geo;
  const Plan* plan;       // pixel-major
  const float* wt;        // packed weights (RectConv's layout)
  const float* bias;      // O
  int64_t out_c;
  const float* x;         // (B, C, H, W)
  int64_t batch;
  float* y;               // (B, O, Ho, Wo)
  const Parallel* par;
};

struct SampleArgs {
  const Geometry* geo;
  const Plan* plan;  // tap-major
  const float* x;
  int64_t batch;
  float* y;  // (B, C * K, Ho, Wo)
  const Parallel* par;
};

struct SumArgs {
  const Geometry* geo;
  const Plan* plan;   // pixel-major
  const float* bias;  // O
  int64_t out_c;
  const float* x;     // (B, K * O, H, W)
  int64_t batch;
  float* y;           // (B, O, Ho, Wo)
  const Parallel* par;
};

struct GatherArgs {
  int64_t length, fan, outputs, channels;
  const int32_t* index;  // [m][f]
  const float* weight;   // [m][f]
  const float* x;        // (B, C, L)
  int64_t batch;
  float* y;              // (B, C, M)
  const Parallel* par;
};

// Run f(i) for i in [0, n) through a face's Parallel; an exception in a task (bad_alloc)
// is rethrown here, after every task ran, never across the runtime's threads.
template <class F>
void parallel_for(const Parallel& par, size_t n, F&& f) {
  struct Box {
    F* f;
    std::mutex mu;
    std::exception_ptr error;
  } box{&f, {}, nullptr};
  par.run(
      n,
      [](void* data, size_t i) {
        Box* b = static_cast<Box*>(data);
        try {
          (*b->f)(i);
        } catch (...) {
          std::lock_guard<std::mutex> lock(b->mu);
          if (!b->error) b->error = std::current_exception();
        }
      },
      &box);
  if (box.error) std::rethrow_exception(box.error);
}

// Floats on a cache line for the loops' tiles and copies, left uninitialised (an
// aligned_vector would zero them), from aligned_vector's allocator
struct AlignedFree {
  void operator()(float* p) const { LineAligned<float>().deallocate(p, 0); }
};
using AlignedFloats = std::unique_ptr<float[], AlignedFree>;
inline AlignedFloats aligned_floats(size_t n) {
  return AlignedFloats(LineAligned<float>().allocate(std::max<size_t>(n, 1)));
}

// Scratch memory for one run (the loops' channels-last copies of the input), taken from and
// given back to a process-wide pool: the layers of a model run one after another, so a few
// buffers serve them all, without a fresh allocation (and its page faults) per run.
// A buffer starts 32 bytes past a cache line (kSkew floats), so that every vector of a row
// whose channels are a multiple of 8 lies in one 32-byte half of a line. glibc's large
// blocks start 16 bytes past a page: their vectors all straddled, and the depthwise loop ran
// 10-25 % slower. 32 past the line rather than on it: a 96-channel 5x5 layer ran ~12 %
// faster so, whatever the weights' alignment, and the other layers measured alike
// (docs/kernels.md, "Alignment").
class Scratch {
 public:
  static constexpr size_t kSkew = 8;
  explicit Scratch(size_t floats);
  ~Scratch();
  Scratch(const Scratch&) = delete;
  Scratch& operator=(const Scratch&) = delete;
  float* get() const { return buf_.get() + kSkew; }

 private:
  AlignedFloats buf_;
  size_t cap_ = 0;
};

#define RECTONNX_DECLARE_ISA(ns)          \
  namespace ns {                          \
  void rect_conv(const ConvArgs& a);      \
  void rect_sample(const SampleArgs& a);  \
  void rect_gather(const GatherArgs& a);  \
  void rect_sum(const SumArgs& a);        \
  }
RECTONNX_DECLARE_ISA(generic)
RECTONNX_DECLARE_ISA(avx2)
#undef RECTONNX_DECLARE_ISA

bool use_avx2();

}  // namespace rectonnx
