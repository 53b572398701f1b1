// Validation, the sampling plan (built once per kernel) and the kernels' set-up.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <sstream>

#include "impl.h"

#if defined(__SANITIZE_ADDRESS__)
#include <sanitizer/asan_interface.h>
#endif

namespace rectonnx {

namespace {

std::string list(const std::vector<int64_t>& v) {
  std::ostringstream s;
  s << "[";
  for (size_t i = 0; i < v.size(); ++i) s << (i ? ", " : "") << v[i];
  s << "]";
  return s.str();
}

[[noreturn]] void fail(const std::string& msg) { throw KernelError(msg); }

void pair(const std::vector<int64_t>& v, const char* name, int64_t* out, int64_t dflt) {
  if (v.empty()) {
    out[0] = out[1] = dflt;
    return;
  }
  if (v.size() != 2) fail(std::string(name) + " must have 2 values (a 2D window), got " + list(v));
  out[0] = v[0];
  out[1] = v[1];
}

}  // namespace

int64_t TensorView::size() const {
  int64_t n = 1;
  for (int64_t d : shape) {
    if (d < 0) fail("a tensor has a negative dimension: " + list(shape));
    if (d && n > (int64_t(1) << 40) / d) fail("a tensor is too large: " + list(shape));
    n *= d;
  }
  return n;
}

Window Window::from_lists(const std::vector<int64_t>& kernel_shape,
                          const std::vector<int64_t>& strides, const std::vector<int64_t>& pads,
                          const std::vector<int64_t>& dilations, int64_t group,
                          int64_t offset_group, int64_t upsample_offsets,
                          int64_t channels_last) {
  Window w;
  if (kernel_shape.size() != 2)
    fail("kernel_shape must have 2 values (a 2D window), got " + list(kernel_shape));
  w.kernel[0] = kernel_shape[0];
  w.kernel[1] = kernel_shape[1];
  pair(strides, "strides", w.stride, 1);
  pair(dilations, "dilations", w.dilation, 1);
  if (pads.empty()) {
    std::fill(w.pads, w.pads + 4, 0);
  } else if (pads.size() == 4) {
    std::copy(pads.begin(), pads.end(), w.pads);
  } else {
    fail("pads must have 4 values (top, left, bottom, right), got " + list(pads));
  }
  w.group = group;
  w.offset_group = offset_group;
  if (upsample_offsets != 0 && upsample_offsets != 1)
    fail("upsample_offsets must be 0 or 1, got " + std::to_string(upsample_offsets));
  w.upsample_offsets = upsample_offsets == 1;
  if (channels_last != 0 && channels_last != 1)
    fail("channels_last must be 0 or 1, got " + std::to_string(channels_last));
  w.channels_last = channels_last == 1;
  w.validate();
  return w;
}

void Window::validate() const {
  auto in = [](int64_t v, int64_t lo) { return v >= lo && v <= kMaxAttribute; };
  for (int a = 0; a < 2; ++a) {
    if (!in(kernel[a], 1))
      fail("kernel_shape values must be in [1, " + std::to_string(kMaxAttribute) + "], got " +
           list({kernel[0], kernel[1]}));
    if (!in(stride[a], 1))
      fail("strides must be in [1, " + std::to_string(kMaxAttribute) + "], got " +
           list({stride[0], stride[1]}));
    if (!in(dilation[a], 1))
      fail("dilations must be in [1, " + std::to_string(kMaxAttribute) + "], got " +
           list({dilation[0], dilation[1]}));
  }
  for (int a = 0; a < 4; ++a)
    if (!in(pads[a], 0))
      fail("pads must be in [0, " + std::to_string(kMaxAttribute) + "], got " +
           list({pads[0], pads[1], pads[2], pads[3]}));
  if (!in(group, 1)) fail("group must be at least 1, got " + std::to_string(group));
  if (!in(offset_group, 1))
    fail("offset_group must be at least 1, got " + std::to_string(offset_group));
}

void Window::set_activation(const std::string& name, const std::vector<float>& params) {
  struct Known {
    const char* name;
    Activation act;
    size_t params;
  };
  static const Known known[] = {{"", Activation::kNone, 0},
                                {"Relu", Activation::kRelu, 0},
                                {"LeakyRelu", Activation::kLeakyRelu, 1},
                                {"Clip", Activation::kClip, 2},
                                {"HardSigmoid", Activation::kHardSigmoid, 2},
                                {"HardSwish", Activation::kHardSwish, 0}};
  for (const Known& k : known) {
    if (name != k.name) continue;
    if (params.size() != k.params)
      fail("activation " + (name.empty() ? std::string("(none)") : name) + " takes " +
           std::to_string(k.params) + " activation_params, got " +
           std::to_string(params.size()));
    for (float v : params)
      if (!std::isfinite(v)) fail("activation_params must be finite");
    if (k.act == Activation::kClip && params[0] > params[1])
      fail("activation Clip needs min <= max, got " + std::to_string(params[0]) + " > " +
           std::to_string(params[1]));
    activation = k.act;
    activation_params[0] = params.size() > 0 ? params[0] : 0.0f;
    activation_params[1] = params.size() > 1 ? params[1] : 0.0f;
    return;
  }
  fail("unknown activation '" + name + "' (none, Relu, LeakyRelu, Clip, HardSigmoid or "
       "HardSwish)");
}

void Window::out_size(int64_t in_h, int64_t in_w, int64_t* out_h, int64_t* out_w) const {
  int64_t in[2] = {in_h, in_w};
  int64_t out[2];
  for (int a = 0; a < 2; ++a) {
    int64_t span = in[a] + pads[a] + pads[a + 2] - dilation[a] * (kernel[a] - 1) - 1;
    if (span < 0)
      fail("the window (kernel " + list({kernel[0], kernel[1]}) + ", dilations " +
           list({dilation[0], dilation[1]}) + ", pads " +
           list({pads[0], pads[1], pads[2], pads[3]}) + ") does not fit the input " +
           list({in_h, in_w}));
    out[a] = span / stride[a] + 1;
  }
  *out_h = out[0];
  *out_w = out[1];
}

Geometry::Geometry(const Window& w, int64_t c, int64_t h, int64_t wd)
    : win(w), channels(c), in_h(h), in_w(wd) {
  win.validate();
  if (c < 1 || h < 1 || wd < 1)
    fail("the input must have at least one channel, row and column, got C, H, W = " +
         list({c, h, wd}));
  if (h > kMaxAttribute * 16 || wd > kMaxAttribute * 16 || h * wd >= (int64_t(1) << 31))
    fail("the input map " + list({h, wd}) + " is too large (H * W must stay below 2^31)");
  if (c % win.offset_group != 0)
    fail("offset_group " + std::to_string(win.offset_group) + " does not divide the " +
         std::to_string(c) + " input channels");
  if (c % win.group != 0)
    fail("group " + std::to_string(win.group) + " does not divide the " + std::to_string(c) +
         " input channels");
  win.out_size(h, wd, &out_h, &out_w);
}

void check_input(const std::vector<int64_t>& x, int64_t channels, const char* what,
                 int channel_axis) {
  const char* layout = channel_axis == 3 ? "(N, H, W, C)" : "(N, C, H, W)";
  if (x.size() != 4) fail(std::string(what) + " must be 4D " + layout + ", got " + list(x));
  for (int64_t d : x)
    if (d < 0) fail(std::string(what) + " has a negative dimension: " + list(x));
  if (channels >= 0 && x[size_t(channel_axis)] != channels)
    fail(std::string(what) + " has " + std::to_string(x[size_t(channel_axis)]) +
         " channels, the kernel " + std::to_string(channels));
}

void Window::input_dims(const std::vector<int64_t>& x, int64_t* c, int64_t* h,
                        int64_t* w) const {
  if (x.size() != 4)
    fail(std::string("X must be 4D ") + (channels_last ? "(N, H, W, C)" : "(N, C, H, W)") +
         ", got " + list(x));
  *c = x[size_t(channel_axis())];
  *h = x[size_t(row_axis())];
  *w = x[size_t(row_axis() + 1)];
}

int64_t checked_batch(int64_t batch, int64_t cameras) {
  if (batch < 0) fail("negative batch " + std::to_string(batch));
  if (cameras > 1 && batch % cameras != 0)
    fail("batch " + std::to_string(batch) + " is not a multiple of the " +
         std::to_string(cameras) + " cameras of the offsets (element f * N + i is camera i)");
  return batch;
}

// ---------------------------------------------------------------------------------------
// The plan

namespace {

// One sample's entry: base index and the weights of base, +ox, +oy, +oy+ox.
inline void sample_entry(double py, double px, int64_t h, int64_t w, int32_t* base,
                         float* wt) {
  wt[0] = wt[1] = wt[2] = wt[3] = 0.0f;
  *base = 0;
  // far outside (and keeps the int conversion defined): zero
  if (!(py > -1.0 && px > -1.0 && py < double(h) && px < double(w))) return;
  double fy = std::floor(py), fx = std::floor(px);
  int64_t y0 = int64_t(fy), x0 = int64_t(fx);
  double ly = py - fy, lx = px - fx;
  int64_t by = h >= 2 ? std::min(std::max(y0, int64_t(0)), h - 2) : 0;
  int64_t bx = w >= 2 ? std::min(std::max(x0, int64_t(0)), w - 2) : 0;
  double acc[4] = {0, 0, 0, 0};
  for (int dy = 0; dy < 2; ++dy) {
    int64_t yy = y0 + dy;
    if (yy < 0 || yy >= h) continue;
    double wy = dy ? ly : 1.0 - ly;
    for (int dx = 0; dx < 2; ++dx) {
      int64_t xx = x0 + dx;
      if (xx < 0 || xx >= w) continue;
      double wx = dx ? lx : 1.0 - lx;
      int64_t sy = yy - by, sx = xx - bx;  // 0 or 1 (0 only on a 1-pixel axis)
      acc[sy * 2 + sx] += wy * wx;
    }
  }
  *base = int32_t(by * w + bx);
  for (int k = 0; k < 4; ++k) wt[k] = float(acc[k]);
}

// Linear align_corners resampling of one axis: source index and weight per output index.
struct Axis {
  std::vector<int64_t> i0, i1;
  std::vector<double> f;
  Axis(int64_t src, int64_t dst) : i0(dst), i1(dst), f(dst) {
    for (int64_t k = 0; k < dst; ++k) {
      double s = (src == 1 || dst == 1) ? 0.0 : double(k) * double(src - 1) / double(dst - 1);
      int64_t a = std::min(int64_t(std::floor(s)), src - 1);
      i0[k] = a;
      i1[k] = std::min(a + 1, src - 1);
      f[k] = s - double(a);
    }
  }
};

}  // namespace

namespace {
std::atomic<int64_t> g_plans{0};
}  // namespace

int64_t plans_built() { return g_plans.load(); }

Plan Plan::build(const Geometry& geo, const TensorView& off, Layout layout) {
  const Window& win = geo.win;
  const int64_t K = win.taps(), G = win.offset_group;
  if (off.data == nullptr) fail("the offsets have no data");
  if (off.shape.size() != 4)
    fail("the offsets must be 4D (cameras, 2 * offset_group * kh * kw, H, W), got " +
         list(off.shape));
  const int64_t n = off.shape[0], ch = off.shape[1], oh = off.shape[2], ow = off.shape[3];
  if (n < 1) fail("the offsets hold no camera (shape " + list(off.shape) + ")");
  if (ch != 2 * G * K)
    fail("the offsets have " + std::to_string(ch) + " channels; 2 * offset_group * kh * kw = " +
         std::to_string(2 * G * K));
  if (win.upsample_offsets) {
    if (oh < 1 || ow < 1) fail("the coarse offsets field is empty: " + list(off.shape));
  } else if (oh != geo.out_h || ow != geo.out_w) {
    fail("the offsets are " + list({oh, ow}) + ", the output " + list({geo.out_h, geo.out_w}) +
         " (give a coarse field with upsample_offsets=1)");
  }
  const int64_t P = geo.pixels();
  const int64_t entries = n * G * K * P;
  if (entries > kMaxPlanBytes / 20)
    fail("the sampling plan would take " + std::to_string(entries * 20 >> 20) +
         " MiB, above the " + std::to_string(kMaxPlanBytes >> 20) + " MiB a kernel may hold");
  const int64_t count = off.size();
  for (int64_t i = 0; i < count; ++i)
    if (!std::isfinite(off.data[i]))
      fail("the offsets hold a non-finite value (" + std::to_string(off.data[i]) +
           ") at flat index " + std::to_string(i));

  Plan plan;
  plan.layout = layout;
  plan.cameras = n;
  plan.groups = G;
  plan.taps = K;
  plan.pixels = P;
  plan.ox = geo.in_w >= 2 ? 1 : 0;
  plan.oy = geo.in_h >= 2 ? geo.in_w : 0;
  plan.base.assign(size_t(entries), 0);
  plan.weight.assign(size_t(entries) * 4, 0.0f);

  Axis ay(oh, geo.out_h), ax(ow, geo.out_w);
  const int64_t plane = oh * ow;
  std::vector<double> field(size_t(2 * K * P));  // one camera and group, dense [2t+k][p]
  for (int64_t c = 0; c < n; ++c) {
    for (int64_t g = 0; g < G; ++g) {
      const float* src = off.data + (c * ch + g * 2 * K) * plane;
      for (int64_t k = 0; k < 2 * K; ++k) {
        const float* s = src + k * plane;
        double* d = field.data() + k * P;
        if (!win.upsample_offsets) {
          for (int64_t p = 0; p < P; ++p) d[p] = s[p];
          continue;
        }
        for (int64_t y = 0; y < geo.out_h; ++y) {
          const float* r0 = s + ay.i0[y] * ow;
          const float* r1 = s + ay.i1[y] * ow;
          double fy = ay.f[y];
          for (int64_t x = 0; x < geo.out_w; ++x) {
            double fx = ax.f[x];
            double top = r0[ax.i0[x]] * (1 - fx) + r0[ax.i1[x]] * fx;
            double bot = r1[ax.i0[x]] * (1 - fx) + r1[ax.i1[x]] * fx;
            d[y * geo.out_w + x] = top * (1 - fy) + bot * fy;
          }
        }
      }
      const size_t e0 = plan.entry(c, g);
      for (int64_t y = 0; y < geo.out_h; ++y) {
        for (int64_t x = 0; x < geo.out_w; ++x) {
          const int64_t p = y * geo.out_w + x;
          for (int64_t t = 0; t < K; ++t) {
            const int64_t i = t / win.kernel[1], j = t % win.kernel[1];
            double py = double(y * win.stride[0] - win.pads[0] + i * win.dilation[0]) +
                        field[size_t((2 * t) * P + p)];
            double px = double(x * win.stride[1] - win.pads[1] + j * win.dilation[1]) +
                        field[size_t((2 * t + 1) * P + p)];
            int32_t b;
            float w[4];
            sample_entry(py, px, geo.in_h, geo.in_w, &b, w);
            if (layout == kPixelMajor) {
              const size_t e = e0 + size_t(p * K + t);
              plan.base[e] = b;
              std::memcpy(&plan.weight[4 * e], w, sizeof w);
            } else {
              const size_t e = e0 + size_t(t * P + p);
              plan.base[e] = b;
              for (int k = 0; k < 4; ++k) plan.weight[size_t(k) * size_t(entries) + e] = w[k];
            }
          }
        }
      }
    }
  }
  ++g_plans;
  return plan;
}

// ---------------------------------------------------------------------------------------
// The kernels

RectConv::RectConv(const Window& win, int64_t in_c, int64_t in_h, int64_t in_w,
                   const TensorView& weight, const float* bias, const TensorView& offsets)
    : geo_(win, in_c, in_h, in_w), out_c_(0) {
  const Window& w = geo_.win;
  if (weight.data == nullptr) fail("the weight has no data");
  if (weight.shape.size() != 4)
    fail("the weight must be 4D (O, C / group, kh, kw), got " + list(weight.shape));
  const int64_t O = weight.shape[0], cg = weight.shape[1];
  if (weight.shape[2] != w.kernel[0] || weight.shape[3] != w.kernel[1])
    fail("the weight's kernel " + list({weight.shape[2], weight.shape[3]}) +
         " differs from kernel_shape " + list({w.kernel[0], w.kernel[1]}));
  if (cg * w.group != in_c)
    fail("the weight takes " + std::to_string(cg) + " channels per group x group " +
         std::to_string(w.group) + ", the input has " + std::to_string(in_c));
  if (O < 1 || O % w.group != 0)
    fail("the weight's " + std::to_string(O) + " output channels are not a positive multiple "
         "of group " + std::to_string(w.group));
  out_c_ = O;
  plan_ = Plan::build(geo_, offsets, Plan::kPixelMajor);
  const int64_t K = w.taps(), og = O / w.group;
  wt_.assign(size_t(O * cg * K), 0.0f);
  const bool depthwise = cg == 1 && og == 1;
  for (int64_t o = 0; o < O; ++o) {
    const int64_t gi = o / og, oi = o % og;
    for (int64_t ci = 0; ci < cg; ++ci)
      for (int64_t t = 0; t < K; ++t) {
        float v = weight.data[(o * cg + ci) * K + t];
        if (depthwise)
          wt_[size_t(t * O + o)] = v;
        else
          wt_[size_t(((gi * K + t) * cg + ci) * og + oi)] = v;
      }
  }
  bias_.assign(size_t(O), 0.0f);
  if (bias)
    for (int64_t o = 0; o < O; ++o) bias_[size_t(o)] = bias[o];
}

namespace {
std::vector<int64_t> layout_shape(const Geometry& g, int64_t batch, int64_t channels) {
  if (g.win.channels_last) return {batch, g.out_h, g.out_w, channels};
  return {batch, channels, g.out_h, g.out_w};
}
}  // namespace

std::vector<int64_t> RectConv::output_shape(int64_t batch) const {
  checked_batch(batch, plan_.cameras);
  return layout_shape(geo_, batch, out_c_);
}

namespace {
bool avx2_for(Isa isa) {
  if (isa == Isa::kAvx2 && !use_avx2())
    fail("the AVX2 loops were asked for on a CPU (or a RECTONNX_KERNELS_ISA) without them");
  return isa == Isa::kAvx2 || (isa == Isa::kAuto && use_avx2());
}
}  // namespace

void RectConv::run(const float* x, int64_t batch, float* y, const Parallel& par, Isa isa) const {
  checked_batch(batch, plan_.cameras);
  if (batch == 0) return;
  ConvArgs a{&geo_, &plan_, wt_.data(), bias_.data(), out_c_, x, batch, y, &par};
  if (avx2_for(isa))
    avx2::rect_conv(a);
  else
    generic::rect_conv(a);
}

RectSample::RectSample(const Window& win, int64_t in_c, int64_t in_h, int64_t in_w,
                       const TensorView& offsets)
    : geo_(win, in_c, in_h, in_w) {
  if (geo_.win.group != 1) fail("RectSample has no group attribute (it samples every channel)");
  if (geo_.win.activation != Activation::kNone) fail("RectSample has no activation (RectConv's)");
  if (geo_.win.channels_last)
    fail("RectSample takes NCHW input only (channels_last is RectConv's and RectSum's)");
  plan_ = Plan::build(geo_, offsets, Plan::kTapMajor);
}

std::vector<int64_t> RectSample::output_shape(int64_t batch) const {
  checked_batch(batch, plan_.cameras);
  return {batch, geo_.channels * geo_.win.taps(), geo_.out_h, geo_.out_w};
}

void RectSample::run(const float* x, int64_t batch, float* y, const Parallel& par,
                     Isa isa) const {
  checked_batch(batch, plan_.cameras);
  if (batch == 0) return;
  SampleArgs a{&geo_, &plan_, x, batch, y, &par};
  if (avx2_for(isa))
    avx2::rect_sample(a);
  else
    generic::rect_sample(a);
}

RectSum::RectSum(const Window& win, int64_t in_c, int64_t in_h, int64_t in_w, const float* bias,
                 const TensorView& offsets)
    : geo_(win, in_c, in_h, in_w), out_c_(0) {
  const Window& w = geo_.win;
  if (w.group != 1) fail("RectSum has no group (its taps' channel blocks are its own)");
  if (w.activation != Activation::kNone) fail("RectSum has no activation (RectConv's)");
  if (w.offset_group != 1) fail("RectSum takes offset_group 1, got " + std::to_string(w.offset_group));
  const int64_t K = w.taps();
  if (in_c % K != 0)
    fail("RectSum's input must hold one block of channels per tap: " + std::to_string(in_c) +
         " channels for " + std::to_string(K) + " taps");
  out_c_ = in_c / K;
  plan_ = Plan::build(geo_, offsets, Plan::kPixelMajor);
  bias_.assign(size_t(out_c_), 0.0f);
  if (bias)
    for (int64_t o = 0; o < out_c_; ++o) bias_[size_t(o)] = bias[o];
}

std::vector<int64_t> RectSum::output_shape(int64_t batch) const {
  checked_batch(batch, plan_.cameras);
  return layout_shape(geo_, batch, out_c_);
}

void RectSum::run(const float* x, int64_t batch, float* y, const Parallel& par, Isa isa) const {
  checked_batch(batch, plan_.cameras);
  if (batch == 0) return;
  SumArgs a{&geo_, &plan_, bias_.data(), out_c_, x, batch, y, &par};
  if (avx2_for(isa))
    avx2::rect_sum(a);
  else
    generic::rect_sum(a);
}

RectGather::RectGather(int64_t length, const TensorView& index, const TensorView& weight) {
  if (index.data == nullptr || weight.data == nullptr) fail("the gather tables have no data");
  if (index.shape.size() != 2)
    fail("the index must be 2D (fan, outputs), got " + list(index.shape));
  if (weight.shape != index.shape)
    fail("the weight " + list(weight.shape) + " must have the index's shape " +
         list(index.shape));
  if (length < 1 || length >= (int64_t(1) << 31))
    fail("the input plane must hold 1 to 2^31 - 1 values, got " + std::to_string(length));
  const int64_t F = index.shape[0], M = index.shape[1];
  if (F < 1 || M < 1) fail("the gather tables are empty: " + list(index.shape));
  if (F * M > kMaxPlanBytes / 8)
    fail("the gather tables would take " + std::to_string(F * M * 8 >> 20) + " MiB, above the " +
         std::to_string(kMaxPlanBytes >> 20) + " MiB a kernel may hold");
  const int32_t* idx = reinterpret_cast<const int32_t*>(index.data);
  length_ = length;
  fan_ = F;
  outputs_ = M;
  index_.assign(size_t(F * M), 0);
  weight_.assign(size_t(F * M), 0.0f);
  for (int64_t f = 0; f < F; ++f)
    for (int64_t m = 0; m < M; ++m) {
      const int32_t i = idx[f * M + m];
      const float w = weight.data[f * M + m];
      if (i < 0 || i >= length)
        fail("index " + std::to_string(i) + " at (" + std::to_string(f) + ", " +
             std::to_string(m) + ") is outside the input plane of " + std::to_string(length) +
             " values");
      if (!std::isfinite(w))
        fail("the weight holds a non-finite value (" + std::to_string(w) + ") at (" +
             std::to_string(f) + ", " + std::to_string(m) + ")");
      index_[size_t(m * F + f)] = i;
      weight_[size_t(m * F + f)] = w;
    }
}

void RectGather::run(const float* x, int64_t batch, int64_t channels, float* y,
                     const Parallel& par, Isa isa) const {
  if (batch < 0 || channels < 1)
    fail("X must have a batch >= 0 and at least one channel, got " +
         list({batch, channels}));
  if (batch == 0) return;
  GatherArgs a{length_, fan_, outputs_, channels, index_.data(), weight_.data(), x, batch, y,
               &par};
  if (avx2_for(isa))
    avx2::rect_gather(a);
  else
    generic::rect_gather(a);
}

namespace {
constexpr size_t kPoolBuffers = 4;
constexpr size_t kPoolBytes = size_t(1) << 30;
std::mutex g_pool_mu;
std::vector<std::pair<size_t, AlignedFloats>> g_pool;
}  // namespace

// The skew's floats before get() are no buffer's: poisoned under AddressSanitizer, so that a
// read there still fails the sanitized harness
static void poison_skew(float* buf, bool on) {
#if defined(__SANITIZE_ADDRESS__)
  if (on)
    ASAN_POISON_MEMORY_REGION(buf, Scratch::kSkew * sizeof(float));
  else
    ASAN_UNPOISON_MEMORY_REGION(buf, Scratch::kSkew * sizeof(float));
#else
  (void)buf;
  (void)on;
#endif
}

Scratch::Scratch(size_t floats) {
  {
    std::lock_guard<std::mutex> lock(g_pool_mu);
    size_t best = g_pool.size();
    for (size_t i = 0; i < g_pool.size(); ++i)
      if (g_pool[i].first >= floats && (best == g_pool.size() || g_pool[i].first < g_pool[best].first))
        best = i;
    if (best < g_pool.size()) {
      cap_ = g_pool[best].first;
      buf_ = std::move(g_pool[best].second);
      g_pool.erase(g_pool.begin() + std::ptrdiff_t(best));
    }
  }
  if (!buf_) {
    cap_ = std::max<size_t>(floats, 1);
    buf_ = aligned_floats(cap_ + kSkew);
  }
  poison_skew(buf_.get(), true);
}

Scratch::~Scratch() {
  if (!buf_) return;
  poison_skew(buf_.get(), false);
  std::lock_guard<std::mutex> lock(g_pool_mu);
  g_pool.emplace_back(cap_, std::move(buf_));
  // keep the largest few, within the byte bound
  std::sort(g_pool.begin(), g_pool.end(),
            [](const auto& a, const auto& b) { return a.first > b.first; });
  size_t bytes = 0, keep = 0;
  while (keep < g_pool.size() && keep < kPoolBuffers &&
         bytes + g_pool[keep].first * sizeof(float) <= kPoolBytes)
    bytes += g_pool[keep++].first * sizeof(float);
  g_pool.resize(keep);
}

bool use_avx2() {
  static const bool yes = [] {
    const char* force = std::getenv("RECTONNX_KERNELS_ISA");
    if (force && std::strcmp(force, "generic") == 0) return false;
#if defined(__x86_64__) || defined(__i386__)
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#else
    return false;
#endif
  }();
  return yes;
}

const char* isa() { return use_avx2() ? "avx2" : "generic"; }

}  // namespace rectonnx
