// rectonnx native kernels: constant-offset rectified convolution (RectConv) on the CPU.
//
// The core knows no runtime: the onnxruntime custom-op library (native/ort) and the OpenVINO
// extension (native/openvino) are thin faces over it. Offsets follow ONNX DeformConv: per
// camera (cameras, 2 * offset_group * kh * kw, Hout, Wout), for tap t = i * kw + j of offset
// group g the pair (dy, dx) at channels g * 2K + 2t and g * 2K + 2t + 1, in input-feature
// pixels; bilinear sampling, zero outside the input map. Optionally the offsets are a coarse
// field (cameras, 2 * og * K, hc, wc) that the core upsamples itself (linear, align_corners:
// node i of hc sits at output row i * (Hout - 1) / (hc - 1)), as rectonnx stores them.
//
// A kernel builds its sampling plan ONCE, when it is made (per camera, offset group, output
// pixel and tap: one base index into the input plane and four bilinear weights; taps off the
// border get zero weights and an index moved inside, so nothing is ever read out of bounds),
// then runs channel-vectorised loops over it. Batch element b uses camera b % cameras (a rig:
// element f * N + i is camera i of frame f); the batch must be a multiple of the cameras.
//
// Every attribute and input is validated; anything malformed throws rectonnx::KernelError
// (never an out-of-bounds read).
#pragma once

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <memory>
#include <mutex>
#include <new>
#include <stdexcept>
#include <string>
#include <vector>

namespace rectonnx {

// Storage the loops read as vectors starts on a cache line (kLineAlign bytes): glibc gives
// 16, and a vector that straddles a 32-byte boundary costs (docs/kernels.md, "Alignment").
constexpr std::align_val_t kLineAlign{64};
template <class T>
struct LineAligned {
  using value_type = T;
  static constexpr std::align_val_t kAlign = kLineAlign;
  LineAligned() = default;
  template <class U>
  LineAligned(const LineAligned<U>&) {}
  T* allocate(size_t n) { return static_cast<T*>(::operator new(n * sizeof(T), kAlign)); }
  void deallocate(T* p, size_t) { ::operator delete(p, kAlign); }
  template <class U>
  bool operator==(const LineAligned<U>&) const { return true; }
  template <class U>
  bool operator!=(const LineAligned<U>&) const { return false; }
};
template <class T>
using aligned_vector = std::vector<T, LineAligned<T>>;

class KernelError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// Largest kernel / stride / dilation / pad value accepted (keeps every size in int64 and
// every input index in int32).
constexpr int64_t kMaxAttribute = 1 << 16;
// Largest sampling plan one kernel may hold (bytes).
constexpr int64_t kMaxPlanBytes = int64_t(4) << 30;

// An activation RectConv applies to each output (ONNX's semantics: Relu, LeakyRelu(alpha),
// Clip(min, max), HardSigmoid(alpha, beta), HardSwish), so that the activation a runtime
// fuses into its own Conv is fused into the custom op too (rectonnx's fuse-epilogue pass).
enum class Activation { kNone, kRelu, kLeakyRelu, kClip, kHardSigmoid, kHardSwish };

// The attributes of a rectified convolution / sampling node (ONNX DeformConv's).
struct Window {
  int64_t kernel[2] = {0, 0};
  int64_t stride[2] = {1, 1};
  int64_t dilation[2] = {1, 1};
  int64_t pads[4] = {0, 0, 0, 0};  // top, left, bottom, right
  int64_t group = 1;
  int64_t offset_group = 1;
  bool upsample_offsets = false;  // offsets are a coarse field (see above)
  // x and y channels-last, (B, H, W, C) and (B, Ho, Wo, O), for RectConv and RectSum: the
  // loops' own layout, so that a runtime whose tensors are channels-last (OpenVINO's CPU
  // plugin) hands them over through a Transpose it folds, and no copy is made either side
  bool channels_last = false;
  // RectConv only (RectSample and RectSum refuse one): see Activation
  Activation activation = Activation::kNone;
  float activation_params[2] = {0.0f, 0.0f};

  // From ONNX-style lists (the faces' attribute reading): sizes are checked here.
  static Window from_lists(const std::vector<int64_t>& kernel_shape,
                           const std::vector<int64_t>& strides,
                           const std::vector<int64_t>& pads,
                           const std::vector<int64_t>& dilations, int64_t group,
                           int64_t offset_group, int64_t upsample_offsets,
                           int64_t channels_last = 0);
  void validate() const;  // throws KernelError
  // The activation from its attribute: "" (none) or an ONNX operator's name above, with
  // that operator's float attributes in order (LeakyRelu 1, Clip 2, HardSigmoid 2; none
  // for the others), finite; throws KernelError for anything else.
  void set_activation(const std::string& name, const std::vector<float>& params);
  int64_t taps() const { return kernel[0] * kernel[1]; }
  // Output size for an input of in_h x in_w (throws when empty).
  void out_size(int64_t in_h, int64_t in_w, int64_t* out_h, int64_t* out_w) const;
  // The (C, H, W) of a 4D input shape in this window's layout (NCHW, or NHWC where
  // channels_last; the batch may be unknown, -1), and the axes of its channels and rows.
  void input_dims(const std::vector<int64_t>& x, int64_t* c, int64_t* h, int64_t* w) const;
  int channel_axis() const { return channels_last ? 3 : 1; }
  int row_axis() const { return channels_last ? 1 : 2; }
};

// A tensor as the faces see it: contiguous float32, row-major.
struct TensorView {
  const float* data = nullptr;
  std::vector<int64_t> shape;
  int64_t size() const;
};

// Which loops run: kAuto picks AVX2 + FMA where the CPU has them (see isa()).
enum class Isa { kAuto, kGeneric, kAvx2 };

// How a face runs tasks in parallel: tasks 0 .. n-1, each exactly once, any order/thread.
class Parallel {
 public:
  virtual ~Parallel() = default;
  virtual void run(size_t n, void (*fn)(void* data, size_t task), void* data) const = 0;
};

class Serial final : public Parallel {
 public:
  void run(size_t n, void (*fn)(void*, size_t), void* data) const override {
    for (size_t i = 0; i < n; ++i) fn(data, i);
  }
};

// The validated geometry of one layer at one input size.
struct Geometry {
  Window win;
  int64_t channels = 0, in_h = 0, in_w = 0, out_h = 0, out_w = 0;
  Geometry(const Window& w, int64_t channels, int64_t in_h, int64_t in_w);
  int64_t pixels() const { return out_h * out_w; }
};

// The sampling plan: for camera c, offset group g, tap t and output pixel p one entry
// (base index into an H x W plane, four weights for base, base + ox, base + oy,
// base + oy + ox). Two layouts: pixel-major (entries of one pixel's taps contiguous; the
// fused conv) and tap-major (one tap's pixels contiguous; the sampling op).
struct Plan {
  enum Layout { kPixelMajor, kTapMajor };
  Layout layout = kPixelMajor;
  int64_t cameras = 0, groups = 0, taps = 0, pixels = 0;
  int64_t ox = 0, oy = 0;
  std::vector<int32_t> base;   // [camera][group][...]: pixel-major [p][t], tap-major [t][p]
  std::vector<float> weight;   // pixel-major: 4 per entry interleaved; tap-major: 4 planes

  static Plan build(const Geometry& geo, const TensorView& offsets, Layout layout);
  size_t entry(int64_t camera, int64_t group) const {
    return size_t(((camera * groups) + group) * taps * pixels);
  }
};

// Fused rectified (grouped / depthwise) convolution: Y = conv(sample(X)), one pass.
//   x (B, C, H, W), weight (O, C / group, kh, kw), bias (O) or none -> y (B, O, Ho, Wo)
class RectConv {
 public:
  RectConv(const Window& win, int64_t in_c, int64_t in_h, int64_t in_w, const TensorView& weight,
           const float* bias, const TensorView& offsets);
  // Output shape for a batch; throws when the batch does not fit the cameras.
  std::vector<int64_t> output_shape(int64_t batch) const;
  void run(const float* x, int64_t batch, float* y, const Parallel& par,
           Isa isa = Isa::kAuto) const;
  const Geometry& geometry() const { return geo_; }
  int64_t out_channels() const { return out_c_; }
  int64_t cameras() const { return plan_.cameras; }

 private:
  Geometry geo_;
  int64_t out_c_;
  aligned_vector<float> wt_;    // depthwise: [t][o]; general: [group][t][ci][oi]
  aligned_vector<float> bias_;  // O (zeros when absent)
  Plan plan_;
};

// Rectified sampling (a deformed im2col): y[b, c * K + t, p] = sample of x[b, c] at tap t of
// output pixel p, so that a 1x1 Conv with the weight reshaped to (O, C / group * K, 1, 1)
// (or a MatMul) gives the convolution.
//   x (B, C, H, W) -> y (B, C * kh * kw, Ho, Wo)
class RectSample {
 public:
  RectSample(const Window& win, int64_t in_c, int64_t in_h, int64_t in_w,
             const TensorView& offsets);
  std::vector<int64_t> output_shape(int64_t batch) const;
  void run(const float* x, int64_t batch, float* y, const Parallel& par,
           Isa isa = Isa::kAuto) const;
  const Geometry& geometry() const { return geo_; }
  int64_t cameras() const { return plan_.cameras; }

 private:
  Geometry geo_;
  Plan plan_;
};

// Rectified tap sum (the sampling half of rectonnx's "mix+sample" form): the input holds, for
// each tap t of the window, a block of O channels (channel t * O + o: a 1x1 Conv "mixed" the
// layer's input into them), and
//   y[b, o, p] = bias[o] + sum_t sample(x[b, t * O + o]) at tap t of output pixel p
// (the window's regular place plus the offsets, bilinear, zero outside), which is the
// rectified convolution when the mixing Conv's weight for block t is the layer's weight at
// tap t. offset_group must be 1.
//   x (B, K * O, H, W), bias (O) or none -> y (B, O, Ho, Wo)
class RectSum {
 public:
  RectSum(const Window& win, int64_t in_c, int64_t in_h, int64_t in_w, const float* bias,
          const TensorView& offsets);
  std::vector<int64_t> output_shape(int64_t batch) const;
  void run(const float* x, int64_t batch, float* y, const Parallel& par,
           Isa isa = Isa::kAuto) const;
  const Geometry& geometry() const { return geo_; }
  int64_t out_channels() const { return out_c_; }
  int64_t cameras() const { return plan_.cameras; }

 private:
  Geometry geo_;
  int64_t out_c_;
  aligned_vector<float> bias_;  // O (zeros when absent)
  Plan plan_;
};

// Rectified gather (the rectified pooling / Resize / ConvTranspose forms of rectonnx, whose
// sampling the pass tabulates): over each input channel's flattened plane of L values,
//   y[b, c, m] = sum_f weight[f, m] * x[b, c, index[f, m]]
//   x (B, C, *) with prod(*) = L -> y (B, C, M); index int32 (F, M) in [0, L), weight (F, M)
// The tables are constants of the model (checked: every index in range, every weight
// finite); entries of weight 0 pad a location's list and are read like the others.
class RectGather {
 public:
  // `index` holds int32 values (its data read as such; shape (F, M)).
  RectGather(int64_t length, const TensorView& index, const TensorView& weight);
  std::vector<int64_t> output_shape(int64_t batch, int64_t channels) const {
    return {batch, channels, outputs_};
  }
  void run(const float* x, int64_t batch, int64_t channels, float* y, const Parallel& par,
           Isa isa = Isa::kAuto) const;
  int64_t length() const { return length_; }
  int64_t fan() const { return fan_; }
  int64_t outputs() const { return outputs_; }

 private:
  int64_t length_ = 0, fan_ = 0, outputs_ = 0;
  std::vector<int32_t> index_;  // [m][f]
  std::vector<float> weight_;   // [m][f]
};

// Input checks the faces share (`channels` at `channel_axis`; -1: any).
void check_input(const std::vector<int64_t>& x_shape, int64_t channels, const char* what,
                 int channel_axis = 1);
int64_t checked_batch(int64_t batch, int64_t cameras);

// How many sampling plans this library has built (a test's proof that a plan is built when
// the kernel is made, not per run).
int64_t plans_built();

// Which vector code runs: "avx2" (AVX2 + FMA, when the CPU has them) or "generic" (SSE2);
// RECTONNX_KERNELS_ISA=generic forces the portable code.
const char* isa();

// A kernel together with the inputs it was built from, for the faces: built once at kernel
// creation when the runtime gives the constants then, else at the first run and rebuilt only
// when the inputs' shapes or contents change (a model whose offsets are an input).
template <class Kernel>
class KernelCache {
 public:
  std::shared_ptr<const Kernel> get() const {
    std::lock_guard<std::mutex> lock(mu_);
    return kernel_;
  }
  // The kernel for these inputs (key: everything the kernel was built from).
  // `constant`: the tensors are the runtime's constants, whose memory never changes while
  // the model is loaded, so equal data pointers mean equal contents (no comparison).
  template <class Make>
  std::shared_ptr<const Kernel> get_or_make(const std::vector<int64_t>& dims,
                                            const std::vector<const TensorView*>& tensors,
                                            Make make, bool constant = false) {
    std::lock_guard<std::mutex> lock(mu_);
    if (kernel_ && same(dims, tensors, constant)) return kernel_;
    kernel_ = std::make_shared<const Kernel>(make());
    dims_ = dims;
    data_.clear();
    shapes_.clear();
    pointers_.clear();
    for (const TensorView* t : tensors) {
      shapes_.push_back(t ? t->shape : std::vector<int64_t>{-1});
      data_.emplace_back(t && t->data ? t->data : nullptr,
                         t && t->data ? t->data + t->size() : nullptr);
      pointers_.push_back(t ? t->data : nullptr);
    }
    return kernel_;
  }

 private:
  bool same(const std::vector<int64_t>& dims, const std::vector<const TensorView*>& tensors,
            bool constant) const {
    if (dims != dims_ || tensors.size() != data_.size()) return false;
    for (size_t i = 0; i < tensors.size(); ++i) {
      const TensorView* t = tensors[i];
      std::vector<int64_t> shape = t ? t->shape : std::vector<int64_t>{-1};
      if (shape != shapes_[i]) return false;
      if (constant && (t ? t->data : nullptr) == pointers_[i]) continue;
      size_t n = t && t->data ? size_t(t->size()) : 0;
      if (n != data_[i].size()) return false;
      if (n && std::memcmp(t->data, data_[i].data(), n * sizeof(float)) != 0) return false;
    }
    return true;
  }
  mutable std::mutex mu_;
  std::shared_ptr<const Kernel> kernel_;
  std::vector<int64_t> dims_;
  std::vector<std::vector<int64_t>> shapes_;
  std::vector<std::vector<float>> data_;
  std::vector<const float*> pointers_;
};

}  // namespace rectonnx
