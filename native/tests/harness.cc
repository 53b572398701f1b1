// A test driver for the core alone (no runtime): small cases of the kernels, with both
// instruction sets and serial / threaded runs, against a direct DeformConv written here
// (float64, every tap's bilinear sample computed from the offsets, no plan) and a direct
// gather (RectGather); and malformed attributes / inputs, each of which must throw
// KernelError. Built with
// -fsanitize=address,undefined by tests/native/test_sanitized_core.py, so that an
// out-of-bounds read or undefined behaviour on any case fails the test.
//
// Prints one line per failure and "harness: N cases, M refusals, 0 failures"; exit 1 on any.
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <functional>
#include <string>
#include <thread>
#include <vector>

#include "../core/src/impl.h"

using rectonnx::KernelError;
using rectonnx::TensorView;
using rectonnx::Window;

namespace {

int failures = 0, cases = 0, refusals = 0;

struct Rng {
  uint64_t s;
  explicit Rng(uint64_t seed) : s(seed * 2654435761u + 1) {}
  double uniform() {  // [0, 1)
    s = s * 6364136223846793005ull + 1442695040888963407ull;
    return double(s >> 11) / double(1ull << 53);
  }
  float normal() { return float((uniform() + uniform() + uniform() - 1.5) * 2.0); }
};

class Threads final : public rectonnx::Parallel {
 public:
  void run(size_t n, void (*fn)(void*, size_t), void* data) const override {
    std::vector<std::thread> pool;
    const size_t k = 3;
    for (size_t w = 0; w < k; ++w)
      pool.emplace_back([=] {
        for (size_t i = w; i < n; i += k) fn(data, i);
      });
    for (auto& t : pool) t.join();
  }
};

double bilinear(const float* img, int64_t h, int64_t w, double y, double x) {
  if (!(y > -1 && x > -1 && y < h && x < w)) return 0.0;
  double y0 = std::floor(y), x0 = std::floor(x), out = 0.0;
  for (int dy = 0; dy < 2; ++dy)
    for (int dx = 0; dx < 2; ++dx) {
      int64_t yy = int64_t(y0) + dy, xx = int64_t(x0) + dx;
      if (yy < 0 || yy >= h || xx < 0 || xx >= w) continue;
      double wy = dy ? y - y0 : 1 - (y - y0), wx = dx ? x - x0 : 1 - (x - x0);
      out += wy * wx * img[yy * w + xx];
    }
  return out;
}

// The dense offsets of camera `cam` at (ch, y, x), upsampling a coarse field when asked.
double offset_at(const Window& win, const TensorView& off, int64_t cam, int64_t ch, int64_t y,
                 int64_t x, int64_t ho, int64_t wo) {
  const int64_t hc = off.shape[2], wc = off.shape[3];
  const float* f = off.data + (cam * off.shape[1] + ch) * hc * wc;
  if (!win.upsample_offsets) return f[y * wc + x];
  double sy = (hc == 1 || ho == 1) ? 0 : double(y) * (hc - 1) / (ho - 1);
  double sx = (wc == 1 || wo == 1) ? 0 : double(x) * (wc - 1) / (wo - 1);
  int64_t y0 = std::min<int64_t>(int64_t(sy), hc - 1), x0 = std::min<int64_t>(int64_t(sx), wc - 1);
  int64_t y1 = std::min(y0 + 1, hc - 1), x1 = std::min(x0 + 1, wc - 1);
  double fy = sy - y0, fx = sx - x0;
  return (f[y0 * wc + x0] * (1 - fx) + f[y0 * wc + x1] * fx) * (1 - fy) +
         (f[y1 * wc + x0] * (1 - fx) + f[y1 * wc + x1] * fx) * fy;
}

// Direct sampled value of input channel c at tap t, output (y, x), batch element b.
double sampled(const Window& win, const float* xb, int64_t C, int64_t H, int64_t W,
               const TensorView& off, int64_t cams, int64_t b, int64_t c, int64_t t, int64_t y,
               int64_t x, int64_t ho, int64_t wo) {
  const int64_t K = win.taps(), g = c / (C / win.offset_group), cam = b % cams;
  const int64_t i = t / win.kernel[1], j = t % win.kernel[1];
  double py = double(y * win.stride[0] - win.pads[0] + i * win.dilation[0]) +
              offset_at(win, off, cam, g * 2 * K + 2 * t, y, x, ho, wo);
  double px = double(x * win.stride[1] - win.pads[1] + j * win.dilation[1]) +
              offset_at(win, off, cam, g * 2 * K + 2 * t + 1, y, x, ho, wo);
  return bilinear(xb + c * H * W, H, W, py, px);
}

// got within 1e-5 of the scale of `want` (or of `scale_of`: an activation's input, whose
// error its output carries at a smaller scale)
void expect_close(const std::string& what, const std::vector<float>& got,
                  const std::vector<double>& want, const std::vector<double>* scale_of = nullptr) {
  double scale = 1e-12, err = 0;
  for (double v : scale_of ? *scale_of : want) scale = std::max(scale, std::fabs(v));
  for (size_t i = 0; i < want.size(); ++i) err = std::max(err, std::fabs(got[i] - want[i]));
  if (!(err <= 1e-5 * scale)) {
    std::printf("FAIL %s: max error %.3g of scale %.3g\n", what.c_str(), err, scale);
    ++failures;
  }
}

struct Case {
  int64_t C, O, H, W, kh, kw, sh, sw, dh, dw, pt, pl, pb, pr, group, og, cams, batch;
  bool upsample;
  double spread;  // offsets' scale (pixels): large ones push taps off the border
};

std::string describe(const Case& k) {
  char buf[256];
  std::snprintf(buf, sizeof buf,
                "C%ld O%ld %ldx%ld k%ldx%ld s%ldx%ld d%ldx%ld p%ld,%ld,%ld,%ld g%ld og%ld cam%ld "
                "b%ld%s",
                long(k.C), long(k.O), long(k.H), long(k.W), long(k.kh), long(k.kw), long(k.sh),
                long(k.sw), long(k.dh), long(k.dw), long(k.pt), long(k.pl), long(k.pb),
                long(k.pr), long(k.group), long(k.og), long(k.cams), long(k.batch),
                k.upsample ? " coarse" : "");
  return buf;
}

void run_case(const Case& k, uint64_t seed) {
  Rng rng(seed);
  Window win = Window::from_lists({k.kh, k.kw}, {k.sh, k.sw}, {k.pt, k.pl, k.pb, k.pr},
                                  {k.dh, k.dw}, k.group, k.og, k.upsample ? 1 : 0);
  int64_t ho, wo;
  win.out_size(k.H, k.W, &ho, &wo);
  const int64_t K = win.taps();
  const int64_t hc = k.upsample ? std::max<int64_t>(1, (ho + 2) / 3) : ho;
  const int64_t wc = k.upsample ? std::max<int64_t>(1, (wo + 2) / 3) : wo;
  std::vector<float> x(size_t(k.batch * k.C * k.H * k.W)), w(size_t(k.O * (k.C / k.group) * K)),
      bias(size_t(k.O)), off(size_t(k.cams * 2 * k.og * K * hc * wc));
  for (auto& v : x) v = rng.normal();
  for (auto& v : w) v = rng.normal();
  for (auto& v : bias) v = rng.normal();
  for (auto& v : off) v = float(rng.normal() * k.spread);
  TensorView tw{w.data(), {k.O, k.C / k.group, k.kh, k.kw}};
  TensorView to{off.data(), {k.cams, 2 * k.og * K, hc, wc}};
  const std::string name = describe(k);

  // reference: direct DeformConv and direct im2col
  const int64_t P = ho * wo, cg = k.C / k.group, ogp = k.O / k.group;
  std::vector<double> conv(size_t(k.batch * k.O * P)), cols(size_t(k.batch * k.C * K * P));
  for (int64_t b = 0; b < k.batch; ++b)
    for (int64_t c = 0; c < k.C; ++c)
      for (int64_t t = 0; t < K; ++t)
        for (int64_t y = 0; y < ho; ++y)
          for (int64_t xx = 0; xx < wo; ++xx)
            cols[size_t(((b * k.C + c) * K + t) * P + y * wo + xx)] =
                sampled(win, x.data() + b * k.C * k.H * k.W, k.C, k.H, k.W, to, k.cams, b, c, t,
                        y, xx, ho, wo);
  for (int64_t b = 0; b < k.batch; ++b)
    for (int64_t o = 0; o < k.O; ++o)
      for (int64_t p = 0; p < P; ++p) {
        const int64_t gr = o / ogp;
        double acc = bias[size_t(o)];
        for (int64_t ci = 0; ci < cg; ++ci)
          for (int64_t t = 0; t < K; ++t)
            acc += double(w[size_t((o * cg + ci) * K + t)]) *
                   cols[size_t(((b * k.C + gr * cg + ci) * K + t) * P + p)];
        conv[size_t((b * k.O + o) * P + p)] = acc;
      }

  Window swin = win;
  swin.group = 1;
  rectonnx::RectConv rc(win, k.C, k.H, k.W, tw, bias.data(), to);
  rectonnx::RectSample rs(swin, k.C, k.H, k.W, to);
  rectonnx::Serial serial;
  Threads threads;
  const rectonnx::Parallel* pars[2] = {&serial, &threads};
  const rectonnx::Isa isas[2] = {rectonnx::Isa::kGeneric, rectonnx::Isa::kAvx2};
  for (rectonnx::Isa isa : isas) {
    if (isa == rectonnx::Isa::kAvx2 && !rectonnx::use_avx2()) continue;
    for (const rectonnx::Parallel* par : pars) {
      std::vector<float> y(size_t(k.batch * k.O * P), NAN), s(size_t(k.batch * k.C * K * P), NAN);
      rc.run(x.data(), k.batch, y.data(), *par, isa);
      rs.run(x.data(), k.batch, s.data(), *par, isa);
      const std::string tag = name + (isa == rectonnx::Isa::kAvx2 ? " avx2" : " generic") +
                              (par == &serial ? "" : " threads");
      expect_close("RectConv " + tag, y, conv);
      expect_close("RectSample " + tag, s, cols);
      ++cases;
    }
  }
  // an activation after the convolution, one per case in turn, against ONNX's definition
  struct Act {
    const char* name;
    std::vector<float> params;
  };
  const Act acts[] = {{"Relu", {}}, {"LeakyRelu", {0.1f}}, {"Clip", {-0.5f, 0.75f}},
                      {"HardSigmoid", {0.3f, 0.4f}}, {"HardSwish", {}}};
  const Act& act = acts[seed % 5];
  Window awin = win;
  awin.set_activation(act.name, act.params);
  std::vector<double> activated(conv);
  const float a0 = act.params.empty() ? 0.0f : act.params[0];
  const float a1 = act.params.size() < 2 ? 0.0f : act.params[1];
  for (double& v : activated) {
    const std::string n = act.name;
    if (n == "Relu") v = std::max(v, 0.0);
    if (n == "LeakyRelu") v = v < 0 ? a0 * v : v;
    if (n == "Clip") v = std::min(std::max(v, double(a0)), double(a1));
    if (n == "HardSigmoid") v = std::min(std::max(a0 * v + a1, 0.0), 1.0);
    if (n == "HardSwish") v = v * std::min(std::max(v / 6 + 0.5, 0.0), 1.0);
  }
  rectonnx::RectConv ra(awin, k.C, k.H, k.W, tw, bias.data(), to);
  for (rectonnx::Isa isa : isas) {
    if (isa == rectonnx::Isa::kAvx2 && !rectonnx::use_avx2()) continue;
    std::vector<float> y(size_t(k.batch * k.O * P), NAN);
    ra.run(x.data(), k.batch, y.data(), threads, isa);
    expect_close(std::string("RectConv + ") + act.name + " " + name +
                     (isa == rectonnx::Isa::kAvx2 ? " avx2" : " generic"),
                 y, activated, &conv);
  }
  if (k.og != 1 || k.C % K != 0) return;
  // RectSum: channel t * O' + o sampled at tap t, summed over the taps, plus the bias
  const int64_t os = k.C / K;
  std::vector<double> sum(size_t(k.batch * os * P));
  for (int64_t b = 0; b < k.batch; ++b)
    for (int64_t o = 0; o < os; ++o)
      for (int64_t p = 0; p < P; ++p) {
        double acc = bias[size_t(o % k.O)];
        for (int64_t t = 0; t < K; ++t) acc += cols[size_t(((b * k.C + t * os + o) * K + t) * P + p)];
        sum[size_t((b * os + o) * P + p)] = acc;
      }
  std::vector<float> sbias(static_cast<size_t>(os));
  for (int64_t o = 0; o < os; ++o) sbias[size_t(o)] = bias[size_t(o % k.O)];
  rectonnx::RectSum rsum(swin, k.C, k.H, k.W, sbias.data(), to);
  for (rectonnx::Isa isa : isas) {
    if (isa == rectonnx::Isa::kAvx2 && !rectonnx::use_avx2()) continue;
    for (const rectonnx::Parallel* par : pars) {
      std::vector<float> y(size_t(k.batch * os * P), NAN);
      rsum.run(x.data(), k.batch, y.data(), *par, isa);
      expect_close("RectSum " + name + (isa == rectonnx::Isa::kAvx2 ? " avx2" : " generic") +
                       (par == &serial ? "" : " threads"),
                   y, sum);
      ++cases;
    }
  }
}

// RectGather on random tables (indices anywhere in the plane, zero-weight padding) against
// the gather in float64; channel counts below, at and past a vector's, with remainders.
void run_gather(int64_t C, int64_t L, int64_t F, int64_t M, int64_t batch, uint64_t seed) {
  Rng rng(seed);
  std::vector<int32_t> idx(size_t(F * M));
  std::vector<float> wt(size_t(F * M)), x(size_t(batch * C * L));
  for (auto& v : idx) v = int32_t(rng.uniform() * double(L)) % int32_t(L);
  for (size_t i = 0; i < wt.size(); ++i) wt[i] = (i % 5 == 4) ? 0.0f : rng.normal();
  for (auto& v : x) v = rng.normal();
  TensorView ti{reinterpret_cast<const float*>(idx.data()), {F, M}}, tw{wt.data(), {F, M}};
  rectonnx::RectGather g(L, ti, tw);
  std::vector<double> ref(size_t(batch * C * M));
  for (int64_t b = 0; b < batch; ++b)
    for (int64_t c = 0; c < C; ++c)
      for (int64_t m = 0; m < M; ++m) {
        double acc = 0;
        for (int64_t f = 0; f < F; ++f)
          acc += double(wt[size_t(f * M + m)]) * x[size_t((b * C + c) * L + idx[size_t(f * M + m)])];
        ref[size_t((b * C + c) * M + m)] = acc;
      }
  for (rectonnx::Isa isa : {rectonnx::Isa::kGeneric, rectonnx::Isa::kAvx2}) {
    if (isa == rectonnx::Isa::kAvx2 && !rectonnx::use_avx2()) continue;
    for (int threaded = 0; threaded < 2; ++threaded) {
      std::vector<float> y(ref.size(), NAN);  // every value written
      if (threaded)
        g.run(x.data(), batch, C, y.data(), Threads(), isa);
      else
        g.run(x.data(), batch, C, y.data(), rectonnx::Serial(), isa);
      expect_close("gather C" + std::to_string(C) + " L" + std::to_string(L) + " F" +
                       std::to_string(F) + " M" + std::to_string(M),
                   y, ref);
    }
  }
  ++cases;
}

// `f` must throw KernelError (a malformed attribute or input).
void refuse(const char* what, const std::function<void()>& f) {
  try {
    f();
  } catch (const KernelError&) {
    ++refusals;
    return;
  } catch (const std::exception& e) {
    std::printf("FAIL refusal %s: threw %s instead of KernelError\n", what, e.what());
    ++failures;
    return;
  }
  std::printf("FAIL refusal %s: accepted\n", what);
  ++failures;
}

void refusals_all() {
  std::vector<float> w(8 * 9, 0.5f), off(2 * 9 * 8 * 8, 0.25f), x(2 * 8 * 8 * 8, 1.0f), y(4096);
  TensorView tw{w.data(), {8, 1, 3, 3}}, to{off.data(), {1, 18, 8, 8}};
  auto win = [](std::vector<int64_t> k, std::vector<int64_t> s, std::vector<int64_t> p,
                std::vector<int64_t> d, int64_t g, int64_t og, int64_t up) {
    return Window::from_lists(k, s, p, d, g, og, up);
  };
  const std::vector<int64_t> k3{3, 3}, one{1, 1}, p1{1, 1, 1, 1};
  refuse("kernel_shape of 1 value", [&] { win({3}, one, p1, one, 1, 1, 0); });
  refuse("kernel_shape 0", [&] { win({0, 3}, one, p1, one, 1, 1, 0); });
  refuse("negative stride", [&] { win(k3, {-1, 1}, p1, one, 1, 1, 0); });
  refuse("stride 0", [&] { win(k3, {0, 1}, p1, one, 1, 1, 0); });
  refuse("dilation 0", [&] { win(k3, one, p1, {1, 0}, 1, 1, 0); });
  refuse("negative pad", [&] { win(k3, one, {1, -1, 1, 1}, one, 1, 1, 0); });
  refuse("3 pads", [&] { win(k3, one, {1, 1, 1}, one, 1, 1, 0); });
  refuse("huge kernel", [&] { win({1 << 20, 3}, one, p1, one, 1, 1, 0); });
  refuse("huge pad", [&] { win(k3, one, {int64_t(1) << 40, 0, 0, 0}, one, 1, 1, 0); });
  refuse("group 0", [&] { win(k3, one, p1, one, 0, 1, 0); });
  refuse("offset_group 0", [&] { win(k3, one, p1, one, 1, 0, 0); });
  refuse("upsample_offsets 2", [&] { win(k3, one, p1, one, 1, 1, 2); });
  const Window dw = win(k3, one, p1, one, 8, 1, 0);
  refuse("group not dividing C", [&] { rectonnx::RectConv(win(k3, one, p1, one, 3, 1, 0), 8, 8, 8, tw, nullptr, to); });
  refuse("offset_group not dividing C", [&] { rectonnx::RectConv(win(k3, one, p1, one, 8, 3, 0), 8, 8, 8, tw, nullptr, to); });
  refuse("weight of the wrong kernel", [&] {
    TensorView t{w.data(), {8, 1, 9, 1}};
    rectonnx::RectConv(dw, 8, 8, 8, t, nullptr, to);
  });
  refuse("weight of the wrong rank", [&] {
    TensorView t{w.data(), {8, 9}};
    rectonnx::RectConv(dw, 8, 8, 8, t, nullptr, to);
  });
  refuse("weight channels vs input", [&] { rectonnx::RectConv(dw, 16, 8, 8, tw, nullptr, to); });
  refuse("no weight data", [&] {
    TensorView t{nullptr, {8, 1, 3, 3}};
    rectonnx::RectConv(dw, 8, 8, 8, t, nullptr, to);
  });
  refuse("offsets of the wrong channel count", [&] {
    TensorView t{off.data(), {1, 16, 8, 9}};
    rectonnx::RectConv(dw, 8, 8, 8, tw, nullptr, t);
  });
  refuse("offsets of the wrong size", [&] {
    TensorView t{off.data(), {1, 18, 4, 16}};
    rectonnx::RectConv(dw, 8, 8, 8, tw, nullptr, t);
  });
  refuse("offsets of the wrong rank", [&] {
    TensorView t{off.data(), {18, 8, 8}};
    rectonnx::RectConv(dw, 8, 8, 8, tw, nullptr, t);
  });
  refuse("offsets with no camera", [&] {
    TensorView t{off.data(), {0, 18, 8, 8}};
    rectonnx::RectConv(dw, 8, 8, 8, tw, nullptr, t);
  });
  refuse("an empty coarse field", [&] {
    TensorView t{off.data(), {1, 18, 0, 8}};
    rectonnx::RectConv(win(k3, one, p1, one, 8, 1, 1), 8, 8, 8, tw, nullptr, t);
  });
  refuse("NaN offsets", [&] {
    std::vector<float> o2(off);
    o2[77] = NAN;
    TensorView t{o2.data(), {1, 18, 8, 8}};
    rectonnx::RectConv(dw, 8, 8, 8, tw, nullptr, t);
  });
  refuse("infinite offsets", [&] {
    std::vector<float> o2(off);
    o2[5] = INFINITY;
    TensorView t{o2.data(), {1, 18, 8, 8}};
    rectonnx::RectSample(win(k3, one, p1, one, 1, 1, 0), 8, 8, 8, t);
  });
  refuse("a window larger than the input", [&] {
    rectonnx::RectSample(win({5, 5}, one, {0, 0, 0, 0}, {3, 3}, 1, 1, 0), 8, 8, 8, to);
  });
  refuse("an empty input", [&] { rectonnx::RectSample(win(k3, one, p1, one, 1, 1, 0), 8, 0, 8, to); });
  refuse("a huge input map", [&] {
    rectonnx::RectSample(win(k3, one, p1, one, 1, 1, 0), 1, int64_t(1) << 20, int64_t(1) << 20, to);
  });
  refuse("RectSample with a group", [&] { rectonnx::RectSample(dw, 8, 8, 8, to); });
  refuse("a batch that is not a multiple of the cameras", [&] {
    std::vector<float> o2(2 * off.size(), 0.1f);
    TensorView t{o2.data(), {2, 18, 8, 8}};
    rectonnx::RectConv k(dw, 8, 8, 8, tw, nullptr, t);
    k.run(x.data(), 1, y.data(), rectonnx::Serial());
  });
  refuse("a 3D input", [&] { rectonnx::check_input({8, 8, 8}, 8, "X"); });
  refuse("RectSum of channels not a multiple of the taps", [&] {
    rectonnx::RectSum(win(k3, one, p1, one, 1, 1, 0), 8, 8, 8, nullptr, to);
  });
  refuse("RectSum with a group", [&] {
    rectonnx::RectSum(win(k3, one, p1, one, 9, 1, 0), 18, 8, 8, nullptr, to);
  });
  refuse("RectSum with offset groups", [&] {
    std::vector<float> o2(2 * off.size(), 0.1f);
    rectonnx::RectSum(win(k3, one, p1, one, 1, 2, 0), 18, 8, 8, nullptr,
                      TensorView{o2.data(), {1, 36, 8, 8}});
  });
  std::vector<int32_t> gi(12, 3);
  std::vector<float> gw(12, 0.5f);
  TensorView ti{reinterpret_cast<const float*>(gi.data()), {3, 4}}, tgw{gw.data(), {3, 4}};
  refuse("a gather index outside the plane", [&] {
    std::vector<int32_t> g2(gi);
    g2[7] = 16;
    TensorView t{reinterpret_cast<const float*>(g2.data()), {3, 4}};
    rectonnx::RectGather(16, t, tgw);
  });
  refuse("a negative gather index", [&] {
    std::vector<int32_t> g2(gi);
    g2[0] = -1;
    TensorView t{reinterpret_cast<const float*>(g2.data()), {3, 4}};
    rectonnx::RectGather(16, t, tgw);
  });
  refuse("a NaN gather weight", [&] {
    std::vector<float> w2(gw);
    w2[11] = NAN;
    TensorView t{w2.data(), {3, 4}};
    rectonnx::RectGather(16, ti, t);
  });
  refuse("gather tables of two shapes", [&] {
    TensorView t{gw.data(), {4, 3}};
    rectonnx::RectGather(16, ti, t);
  });
  refuse("a gather index of the wrong rank", [&] {
    TensorView t{reinterpret_cast<const float*>(gi.data()), {12}};
    rectonnx::RectGather(16, t, TensorView{gw.data(), {12}});
  });
  refuse("empty gather tables", [&] {
    TensorView t{reinterpret_cast<const float*>(gi.data()), {0, 4}};
    rectonnx::RectGather(16, t, TensorView{gw.data(), {0, 4}});
  });
  refuse("an empty gather plane", [&] { rectonnx::RectGather(0, ti, tgw); });
  refuse("a gather without channels", [&] {
    rectonnx::RectGather g(16, ti, tgw);
    g.run(x.data(), 1, 0, y.data(), rectonnx::Serial());
  });
  refuse("an input of other channels", [&] { rectonnx::check_input({1, 4, 8, 8}, 8, "X"); });
  auto act = [&](const char* name, std::vector<float> params) {
    Window w = win(k3, one, p1, one, 1, 1, 0);
    w.set_activation(name, params);
  };
  refuse("an unknown activation", [&] { act("Gelu", {}); });
  refuse("Relu with a parameter", [&] { act("Relu", {1.0f}); });
  refuse("Clip with one bound", [&] { act("Clip", {0.0f}); });
  refuse("Clip's min above its max", [&] { act("Clip", {1.0f, -1.0f}); });
  refuse("a NaN parameter", [&] { act("LeakyRelu", {NAN}); });
  refuse("an infinite parameter", [&] { act("HardSigmoid", {INFINITY, 0.5f}); });
  refuse("an activation on RectSample", [&] {
    Window w = win(k3, one, p1, one, 1, 1, 0);
    w.set_activation("Relu", {});
    TensorView off;
    rectonnx::RectSample(w, 4, 8, 8, off);
  });
}

}  // namespace

int main() {
  // small cases: odd sizes, strides, dilations, asymmetric pads, taps off the border (large
  // offsets), 1-pixel axes, groups, offset groups, rigs, batches, coarse offsets, stems
  const Case all[] = {
      {8, 8, 7, 9, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 8, 1, 1, 1, false, 1.5},
      {24, 24, 11, 13, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 24, 1, 1, 2, false, 3.0},
      {40, 40, 9, 11, 5, 5, 2, 2, 1, 1, 2, 2, 2, 2, 40, 1, 1, 1, false, 2.0},
      {13, 13, 10, 7, 5, 5, 1, 2, 2, 1, 2, 1, 3, 0, 13, 1, 2, 2, false, 4.0},
      {3, 8, 15, 17, 7, 7, 2, 2, 1, 1, 3, 3, 3, 3, 1, 1, 1, 1, false, 2.0},
      {3, 5, 9, 8, 7, 7, 2, 2, 1, 1, 3, 2, 3, 4, 1, 1, 2, 4, true, 1.0},
      {8, 12, 9, 9, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 4, 2, 1, 1, false, 1.5},
      {16, 16, 8, 10, 3, 3, 2, 1, 2, 2, 0, 3, 2, 1, 16, 4, 1, 1, true, 2.0},
      {6, 12, 7, 7, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 6, 1, 3, 3, false, 1.0},
      {4, 4, 1, 9, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 4, 1, 1, 1, false, 1.5},
      {4, 4, 6, 1, 3, 1, 1, 1, 1, 1, 1, 0, 1, 0, 2, 2, 1, 1, false, 1.5},
      {5, 5, 1, 1, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 5, 1, 1, 2, false, 0.7},
      {9, 9, 12, 12, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 9, 1, 1, 1, false, 40.0},
      {33, 33, 6, 7, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 33, 1, 2, 2, true, 1.0},
      {16, 32, 8, 9, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, false, 1.0},
      // depthwise past 128 channels an offset group: bands of 64, the last narrower
      {200, 200, 6, 7, 5, 5, 1, 1, 1, 1, 2, 2, 2, 2, 200, 1, 2, 2, true, 2.0},
      {300, 300, 5, 6, 3, 3, 2, 1, 1, 1, 1, 1, 1, 1, 300, 2, 1, 2, false, 1.5},
      // one group: few-channel stems (1 and 4 channels, from 4-float pixels), offset groups,
      // 6-pixel blocks with output channels left over a vector, wide samples (2 pixels)
      {1, 12, 9, 11, 5, 5, 2, 1, 1, 1, 2, 2, 2, 1, 1, 1, 1, 2, false, 2.0},
      {4, 19, 8, 7, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 2, 2, true, 1.5},
      {8, 20, 7, 8, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 2, 1, 1, false, 1.5},
      {64, 70, 6, 7, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, false, 1.0},
      {130, 8, 5, 6, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 2, false, 1.0},
      // RectSum too (C a multiple of the taps, offset_group 1): 2, 16 and 37 channels a tap
      {18, 4, 7, 9, 3, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 2, false, 2.0},
      {144, 4, 9, 8, 3, 3, 1, 1, 2, 2, 2, 2, 2, 2, 1, 1, 2, 2, true, 1.5},
      {333, 8, 6, 7, 3, 3, 2, 1, 1, 1, 1, 0, 1, 2, 1, 1, 1, 1, false, 3.0},
      {50, 5, 8, 8, 5, 5, 1, 1, 1, 1, 2, 2, 2, 2, 1, 1, 1, 1, true, 1.0},
  };
  uint64_t seed = 1;
  for (const Case& k : all) run_case(k, seed++);
  // RectGather: C, L, F, M, batch
  const int64_t gathers[][5] = {{1, 7, 1, 5, 1},   {3, 20, 4, 33, 2},   {8, 30, 4, 19, 1},
                                {24, 48, 4, 96, 2}, {37, 50, 9, 41, 3},  {96, 12, 16, 7, 1}};
  for (const auto& g : gathers) run_gather(g[0], g[1], g[2], g[3], g[4], seed++);
  refusals_all();
  std::printf("harness: %d cases, %d refusals, %d failures (isa %s)\n", cases, refusals, failures,
              rectonnx::isa());
  return failures ? 1 : 0;
}
