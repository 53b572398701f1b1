// onnxruntime custom-op library for the rectonnx kernels: domain "ai.rectonnx", version 1,
// ops RectConv, RectSample, RectSum and RectGather (docs/kernels.md). Built against onnxruntime's C API only,
// asking for API version 17 (the newest function used, KernelContext_ParallelFor, is from
// 1.17), so one build loads in every onnxruntime from 1.17 on (tested: 1.32).
//
// Load: SessionOptions.register_custom_ops_library(path) (Python), or
// Ort::SessionOptions::RegisterCustomOpsLibrary / OrtApi::RegisterCustomOpsLibrary_V2 (C++).
//
// The kernel is made when the session creates it: the weight, bias and offsets are read then
// (KernelInfoGetConstantInput_tensor) and the sampling plan is built once; inputs that are
// not constants at that point (a model whose offsets are an input) are read at the first run
// and the plan is rebuilt only when they change. The loops run on the session's intra-op
// threads (KernelContext_ParallelFor).
#define ORT_API_MANUAL_INIT
#include <onnxruntime_c_api.h>

#include <atomic>
#include <cstring>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "rectonnx/kernels.h"

namespace {

constexpr uint32_t kApiVersion = 17;
constexpr const char* kDomain = "ai.rectonnx";
const OrtApi* g_api = nullptr;

struct OrtFailure {
  std::string msg;
  OrtErrorCode code;
};

void check(OrtStatus* st) {
  if (st == nullptr) return;
  std::string msg = g_api->GetErrorMessage(st);
  OrtErrorCode code = g_api->GetErrorCode(st);
  g_api->ReleaseStatus(st);
  throw OrtFailure{msg, code};
}

// An optional attribute: false when absent; other errors (a wrong type) propagate, naming
// the attribute.
bool absent(OrtStatus* st, const char* name, const char* type) {
  if (st == nullptr) return false;
  std::string msg = g_api->GetErrorMessage(st);
  OrtErrorCode code = g_api->GetErrorCode(st);
  g_api->ReleaseStatus(st);
  if (msg.find("No attribute") != std::string::npos) return true;
  throw OrtFailure{std::string("attribute '") + name + "' must be " + type + " (" + msg + ")",
                   code};
}

// An optional array attribute through the C API's getter for its element type (`get`:
// first the size, then the values); false when absent.
template <class T, class Get>
bool get_array(const OrtKernelInfo* info, const char* name, const char* type, Get get,
               std::vector<T>* out) {
  size_t n = 0;
  if (absent(get(info, name, nullptr, &n), name, type)) return false;
  out->assign(n, T());
  if (n) check(get(info, name, out->data(), &n));
  return true;
}

bool get_ints(const OrtKernelInfo* info, const char* name, std::vector<int64_t>* out) {
  return get_array(info, name, "ints", g_api->KernelInfoGetAttributeArray_int64, out);
}

bool get_floats(const OrtKernelInfo* info, const char* name, std::vector<float>* out) {
  return get_array(info, name, "floats", g_api->KernelInfoGetAttributeArray_float, out);
}

std::string get_string(const OrtKernelInfo* info, const char* name) {
  size_t n = 0;
  if (absent(g_api->KernelInfoGetAttribute_string(info, name, nullptr, &n), name, "a string"))
    return "";
  std::string s(n, '\0');
  if (n) check(g_api->KernelInfoGetAttribute_string(info, name, &s[0], &n));
  while (!s.empty() && s.back() == '\0') s.pop_back();  // the size counts the terminator
  return s;
}

int64_t get_int(const OrtKernelInfo* info, const char* name, int64_t dflt) {
  int64_t v = 0;
  if (absent(g_api->KernelInfoGetAttribute_int64(info, name, &v), name, "an int")) return dflt;
  return v;
}

std::string node_name(const OrtKernelInfo* info) {
  size_t n = 0;
  OrtStatus* st = g_api->KernelInfo_GetNodeName(info, nullptr, &n);
  if (st) g_api->ReleaseStatus(st);
  if (st || n == 0) return "";
  std::string s(n, '\0');
  st = g_api->KernelInfo_GetNodeName(info, &s[0], &n);
  if (st) {
    g_api->ReleaseStatus(st);
    return "";
  }
  s.resize(std::strlen(s.c_str()));
  return s;
}

// A float (or, with `int32`, an int32) tensor's view (shape + data); `what` names it in
// errors. An int32 tensor's data is held as its bytes (RectGather reads them as int32).
rectonnx::TensorView view(const OrtValue* v, const char* what, bool int32 = false) {
  OrtTensorTypeAndShapeInfo* info = nullptr;
  check(g_api->GetTensorTypeAndShape(v, &info));
  std::unique_ptr<OrtTensorTypeAndShapeInfo, void (*)(OrtTensorTypeAndShapeInfo*)> hold(
      info, [](OrtTensorTypeAndShapeInfo* p) { g_api->ReleaseTensorTypeAndShapeInfo(p); });
  ONNXTensorElementDataType type;
  check(g_api->GetTensorElementType(info, &type));
  if (type != (int32 ? ONNX_TENSOR_ELEMENT_DATA_TYPE_INT32 : ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT))
    throw rectonnx::KernelError(std::string(what) + (int32 ? " must be int32" : " must be float32"));
  size_t rank = 0;
  check(g_api->GetDimensionsCount(info, &rank));
  rectonnx::TensorView t;
  t.shape.assign(rank, 0);
  if (rank) check(g_api->GetDimensions(info, t.shape.data(), rank));
  void* data = nullptr;
  check(g_api->GetTensorMutableData(const_cast<OrtValue*>(v), &data));
  t.data = static_cast<const float*>(data);
  return t;
}

// The input's static shape at kernel creation (-1 where symbolic), or empty.
std::vector<int64_t> static_input_shape(const OrtKernelInfo* info, size_t i) {
  OrtTypeInfo* ti = nullptr;
  if (g_api->KernelInfo_GetInputTypeInfo(info, i, &ti) != nullptr || ti == nullptr) return {};
  std::unique_ptr<OrtTypeInfo, void (*)(OrtTypeInfo*)> hold(
      ti, [](OrtTypeInfo* p) { g_api->ReleaseTypeInfo(p); });
  const OrtTensorTypeAndShapeInfo* tsi = nullptr;
  if (g_api->CastTypeInfoToTensorInfo(ti, &tsi) != nullptr || tsi == nullptr) return {};
  size_t rank = 0;
  if (g_api->GetDimensionsCount(tsi, &rank) != nullptr) return {};
  std::vector<int64_t> d(rank);
  if (rank && g_api->GetDimensions(tsi, d.data(), rank) != nullptr) return {};
  return d;
}

class OrtParallel final : public rectonnx::Parallel {
 public:
  explicit OrtParallel(OrtKernelContext* ctx) : ctx_(ctx) {}
  void run(size_t n, void (*fn)(void*, size_t), void* data) const override {
    if (n == 0) return;
    if (n == 1) {
      fn(data, 0);
      return;
    }
    check(g_api->KernelContext_ParallelFor(ctx_, fn, n, 0, data));
  }

 private:
  OrtKernelContext* ctx_;
};

// ---------------------------------------------------------------------------------------

enum class Kind { kConv, kSample, kGather, kSum };

struct Kernel {
  Kind kind;
  std::string name;  // "RectConv 'node'"
  rectonnx::Window win;
  bool kernel_given = false;
  rectonnx::KernelCache<rectonnx::RectConv> conv;
  rectonnx::KernelCache<rectonnx::RectSample> sample;
  rectonnx::KernelCache<rectonnx::RectGather> gather;
  rectonnx::KernelCache<rectonnx::RectSum> sum;
  std::shared_ptr<const rectonnx::RectSum> sum0;
  std::shared_ptr<const rectonnx::RectConv> conv0;  // built at creation
  std::shared_ptr<const rectonnx::RectSample> sample0;
  std::shared_ptr<const rectonnx::RectGather> gather0;
};

// X's plane length (the product of its dims after N, C), -1 where unknown.
int64_t plane_length(const std::vector<int64_t>& xs) {
  if (xs.size() < 3) return -1;
  int64_t n = 1;
  for (size_t i = 2; i < xs.size(); ++i) {
    if (xs[i] < 0) return -1;
    n *= xs[i];
  }
  return n;
}

std::shared_ptr<const rectonnx::RectGather> make_gather(Kernel& k, int64_t length,
                                                        const rectonnx::TensorView& index,
                                                        const rectonnx::TensorView& weight) {
  // the cache compares the index's bytes (int32, 4 bytes a value, as floats' are)
  return k.gather.get_or_make({length}, {&index, &weight}, [&] {
    return rectonnx::RectGather(length, index, weight);
  });
}

rectonnx::Window read_window(const OrtKernelInfo* info, Kind kind, bool* kernel_given) {
  if (kind == Kind::kGather) return rectonnx::Window::from_lists({1, 1}, {}, {}, {}, 1, 1, 0);
  std::vector<int64_t> ks, st, pads, dil;
  *kernel_given = get_ints(info, "kernel_shape", &ks);
  get_ints(info, "strides", &st);
  get_ints(info, "pads", &pads);
  get_ints(info, "dilations", &dil);
  const int64_t group = get_int(info, "group", 1);
  const int64_t og = get_int(info, "offset_group", 1);
  const int64_t up = get_int(info, "upsample_offsets", 0);
  const int64_t cl = get_int(info, "channels_last", 0);
  const char* op = kind == Kind::kSum ? "RectSum" : "RectSample";
  if ((kind == Kind::kSample || kind == Kind::kSum) && !*kernel_given)
    throw rectonnx::KernelError(std::string(op) + " needs kernel_shape");
  if (!*kernel_given) ks = {1, 1};  // replaced by the weight's once it is known
  if ((kind == Kind::kSample || kind == Kind::kSum) && group != 1)
    throw rectonnx::KernelError(std::string(op) + " has no group, got " + std::to_string(group));
  rectonnx::Window w = rectonnx::Window::from_lists(ks, st, pads, dil, group, og, up, cl);
  std::vector<float> params;
  get_floats(info, "activation_params", &params);
  w.set_activation(get_string(info, "activation"), params);  // RectConv's: the others refuse one
  return w;
}

// The kernel's window with the weight's kernel size where kernel_shape is not given.
rectonnx::Window conv_window(const Kernel& k, const rectonnx::TensorView& w) {
  rectonnx::Window win = k.win;
  if (!k.kernel_given && w.shape.size() == 4) {
    win.kernel[0] = w.shape[2];
    win.kernel[1] = w.shape[3];
  }
  return win;
}

std::shared_ptr<const rectonnx::RectConv> make_conv(Kernel& k, const std::vector<int64_t>& xs,
                                                    const rectonnx::TensorView& w,
                                                    const rectonnx::TensorView* b,
                                                    const rectonnx::TensorView& off) {
  if (b) {
    if (b->shape.size() != 1 || w.shape.empty() || b->shape[0] != w.shape[0])
      throw rectonnx::KernelError("the bias must be 1D with one value per output channel");
  }
  std::vector<int64_t> dims(3);
  k.win.input_dims(xs, &dims[0], &dims[1], &dims[2]);
  return k.conv.get_or_make(dims, {&w, b, &off}, [&] {
    return rectonnx::RectConv(conv_window(k, w), dims[0], dims[1], dims[2], w,
                              b ? b->data : nullptr, off);
  });
}

std::shared_ptr<const rectonnx::RectSample> make_sample(Kernel& k, const std::vector<int64_t>& xs,
                                                        const rectonnx::TensorView& off) {
  std::vector<int64_t> dims{xs[1], xs[2], xs[3]};
  return k.sample.get_or_make(dims, {&off}, [&] {
    return rectonnx::RectSample(k.win, xs[1], xs[2], xs[3], off);
  });
}

std::shared_ptr<const rectonnx::RectSum> make_sum(Kernel& k, const std::vector<int64_t>& xs,
                                                  const rectonnx::TensorView& off,
                                                  const rectonnx::TensorView* b) {
  const int64_t K = k.win.taps();
  std::vector<int64_t> dims(3);
  k.win.input_dims(xs, &dims[0], &dims[1], &dims[2]);
  if (b && (b->shape.size() != 1 || K < 1 || b->shape[0] * K != dims[0]))
    throw rectonnx::KernelError("the bias must be 1D with one value per output channel");
  return k.sum.get_or_make(dims, {&off, b}, [&] {
    return rectonnx::RectSum(k.win, dims[0], dims[1], dims[2], b ? b->data : nullptr, off);
  });
}

bool constant_input(const OrtKernelInfo* info, size_t i, rectonnx::TensorView* out,
                    const char* what, bool int32 = false) {
  int is_const = 0;
  const OrtValue* v = nullptr;
  if (g_api->KernelInfoGetConstantInput_tensor(info, i, &is_const, &v) != nullptr) return false;
  if (!is_const || v == nullptr) return false;
  *out = view(v, what, int32);
  return true;
}

OrtStatus* status(const std::string& where, const char* msg, OrtErrorCode code) {
  return g_api->CreateStatus(code, (where + ": " + msg).c_str());
}

template <class F>
OrtStatus* guarded(const std::string& where, F f) {
  try {
    f();
    return nullptr;
  } catch (const OrtFailure& e) {
    return status(where, e.msg.c_str(), e.code);
  } catch (const rectonnx::KernelError& e) {
    return status(where, e.what(), ORT_INVALID_ARGUMENT);
  } catch (const std::bad_alloc&) {
    return status(where, "out of memory", ORT_FAIL);
  } catch (const std::exception& e) {
    return status(where, e.what(), ORT_FAIL);
  }
}

// ---------------------------------------------------------------------------------------
// OrtCustomOp callbacks

struct OpDef {
  OrtCustomOp op;
  Kind kind;
  const char* name;
};

const OpDef* def(const OrtCustomOp* op) { return reinterpret_cast<const OpDef*>(op); }

OrtStatus* ORT_API_CALL create_kernel(const OrtCustomOp* op, const OrtApi*,
                                      const OrtKernelInfo* info, void** out) {
  const OpDef* d = def(op);
  std::string where = std::string(kDomain) + " " + d->name;
  try {
    std::string n = node_name(info);
    if (!n.empty()) where += " '" + n + "'";
  } catch (...) {
  }
  return guarded(where, [&] {
    auto k = std::make_unique<Kernel>();
    k->kind = d->kind;
    k->name = where;
    k->win = read_window(info, d->kind, &k->kernel_given);
    size_t inputs = 0;
    check(g_api->KernelInfo_GetInputCount(info, &inputs));
    // the constants, now: build the plan at creation when the input's size is known
    std::vector<int64_t> xs = static_input_shape(info, 0);
    if (d->kind == Kind::kGather) {
      rectonnx::TensorView index, weight;
      const int64_t length = plane_length(xs);
      if (length > 0 && constant_input(info, 1, &index, "index", true) &&
          constant_input(info, 2, &weight, "weight"))
        k->gather0 = make_gather(*k, length, index, weight);
      *out = k.release();
      return;
    }
    const bool sized = xs.size() == 4 && xs[1] > 0 && xs[2] > 0 && xs[3] > 0;
    if (xs.size() && xs.size() != 4)
      throw rectonnx::KernelError("X must be 4D (N, C, H, W)");
    if (d->kind == Kind::kConv) {
      rectonnx::TensorView w, off, b;
      const bool cw = constant_input(info, 1, &w, "W");
      const bool co = constant_input(info, 2, &off, "offsets");
      const bool has_b = inputs > 3;
      const bool cb = has_b && constant_input(info, 3, &b, "B");
      if (sized && cw && co && (!has_b || cb)) k->conv0 = make_conv(*k, xs, w, cb ? &b : nullptr, off);
    } else if (d->kind == Kind::kSum) {
      rectonnx::TensorView off, b;
      const bool co = constant_input(info, 1, &off, "offsets");
      const bool has_b = inputs > 2;
      const bool cb = has_b && constant_input(info, 2, &b, "B");
      if (sized && co && (!has_b || cb)) k->sum0 = make_sum(*k, xs, off, cb ? &b : nullptr);
    } else {
      rectonnx::TensorView off;
      if (sized && constant_input(info, 1, &off, "offsets")) k->sample0 = make_sample(*k, xs, off);
    }
    *out = k.release();
  });
}

OrtStatus* ORT_API_CALL compute(void* kernel, OrtKernelContext* ctx) {
  Kernel& k = *static_cast<Kernel*>(kernel);
  return guarded(k.name, [&] {
    const OrtValue* xv = nullptr;
    check(g_api->KernelContext_GetInput(ctx, 0, &xv));
    rectonnx::TensorView x = view(xv, "X");
    if (k.kind != Kind::kGather) rectonnx::check_input(x.shape, -1, "X", k.win.channel_axis());
    const int64_t batch = x.shape.empty() ? 0 : x.shape[0];
    OrtParallel par(ctx);
    OrtValue* yv = nullptr;
    void* ydata = nullptr;
    auto fits = [&](const rectonnx::Geometry& g) {
      int64_t c = 0, h = 0, w = 0;
      k.win.input_dims(x.shape, &c, &h, &w);
      return g.channels == c && g.in_h == h && g.in_w == w;
    };
    auto input = [&](size_t i, const char* what, rectonnx::TensorView* t, bool int32 = false) {
      size_t n = 0;
      check(g_api->KernelContext_GetInputCount(ctx, &n));
      const OrtValue* v = nullptr;
      if (i < n) check(g_api->KernelContext_GetInput(ctx, i, &v));
      if (v) *t = view(v, what, int32);
      return v != nullptr;
    };
    if (k.kind == Kind::kGather) {
      if (x.shape.size() < 3)
        throw rectonnx::KernelError("X must be at least 3D (N, C, ...), got " +
                                    std::to_string(x.shape.size()) + "D");
      const int64_t length = plane_length(x.shape);
      std::shared_ptr<const rectonnx::RectGather> kg = k.gather0;
      if (!kg || kg->length() != length) {
        rectonnx::TensorView index, weight;
        if (!input(1, "index", &index, true) || !input(2, "weight", &weight))
          throw rectonnx::KernelError("RectGather needs X, index and weight");
        kg = make_gather(k, length, index, weight);
      }
      std::vector<int64_t> ys = kg->output_shape(batch, x.shape[1]);
      check(g_api->KernelContext_GetOutput(ctx, 0, ys.data(), ys.size(), &yv));
      check(g_api->GetTensorMutableData(yv, &ydata));
      kg->run(x.data, batch, x.shape[1], static_cast<float*>(ydata), par);
      return;
    }
    if (k.kind == Kind::kSum) {
      std::shared_ptr<const rectonnx::RectSum> ks = k.sum0;
      if (!ks || !fits(ks->geometry())) {
        rectonnx::TensorView off, b;
        if (!input(1, "offsets", &off)) throw rectonnx::KernelError("RectSum needs X and offsets");
        const bool has_b = input(2, "B", &b);
        ks = make_sum(k, x.shape, off, has_b ? &b : nullptr);
      }
      std::vector<int64_t> ys = ks->output_shape(batch);
      check(g_api->KernelContext_GetOutput(ctx, 0, ys.data(), ys.size(), &yv));
      check(g_api->GetTensorMutableData(yv, &ydata));
      ks->run(x.data, batch, static_cast<float*>(ydata), par);
      return;
    }
    if (k.kind == Kind::kConv) {
      // built at creation from constants; else from this run's inputs (cached while equal)
      std::shared_ptr<const rectonnx::RectConv> kc = k.conv0;
      if (!kc || !fits(kc->geometry())) {
        rectonnx::TensorView w, off, b;
        if (!input(1, "W", &w) || !input(2, "offsets", &off))
          throw rectonnx::KernelError("RectConv needs X, W and offsets");
        const bool has_b = input(3, "B", &b);
        kc = make_conv(k, x.shape, w, has_b ? &b : nullptr, off);
      }
      std::vector<int64_t> ys = kc->output_shape(batch);
      check(g_api->KernelContext_GetOutput(ctx, 0, ys.data(), ys.size(), &yv));
      check(g_api->GetTensorMutableData(yv, &ydata));
      kc->run(x.data, batch, static_cast<float*>(ydata), par);
    } else {
      std::shared_ptr<const rectonnx::RectSample> ks = k.sample0;
      if (!ks || !fits(ks->geometry())) {
        rectonnx::TensorView off;
        if (!input(1, "offsets", &off)) throw rectonnx::KernelError("RectSample needs X and offsets");
        ks = make_sample(k, x.shape, off);
      }
      std::vector<int64_t> ys = ks->output_shape(batch);
      check(g_api->KernelContext_GetOutput(ctx, 0, ys.data(), ys.size(), &yv));
      check(g_api->GetTensorMutableData(yv, &ydata));
      ks->run(x.data, batch, static_cast<float*>(ydata), par);
    }
  });
}

void ORT_API_CALL destroy(void* kernel) { delete static_cast<Kernel*>(kernel); }

// ---------------------------------------------------------------------------------------
// Shape inference: the output's shape (batch symbol kept) from the inputs' and the
// attributes, so that onnxruntime plans the graph after the node with it

bool shape_attr(const OrtShapeInferContext* ctx, const char* name, OrtOpAttrType type,
                std::vector<int64_t>* out) {
  const OrtOpAttr* attr = nullptr;
  OrtStatus* st = g_api->ShapeInferContext_GetAttribute(ctx, name, &attr);
  if (st) g_api->ReleaseStatus(st);
  if (st || attr == nullptr) return false;
  size_t bytes = 0;
  st = g_api->ReadOpAttr(attr, type, nullptr, 0, &bytes);
  if (st) g_api->ReleaseStatus(st);
  if (bytes == 0) return type == ORT_OP_ATTR_INTS ? (out->clear(), true) : false;
  out->assign(bytes / sizeof(int64_t), 0);
  st = g_api->ReadOpAttr(attr, type, out->data(), bytes, &bytes);
  if (st) {
    g_api->ReleaseStatus(st);
    return false;
  }
  return true;
}

int64_t shape_int(const OrtShapeInferContext* ctx, const char* name, int64_t dflt) {
  std::vector<int64_t> v;
  return shape_attr(ctx, name, ORT_OP_ATTR_INT, &v) && v.size() == 1 ? v[0] : dflt;
}

struct Shape {
  std::vector<int64_t> dims;
  std::vector<std::string> symbols;
};

bool input_shape(const OrtShapeInferContext* ctx, size_t i, Shape* out) {
  OrtTensorTypeAndShapeInfo* info = nullptr;
  OrtStatus* st = g_api->ShapeInferContext_GetInputTypeShape(ctx, i, &info);
  if (st) g_api->ReleaseStatus(st);
  if (st || info == nullptr) return false;  // owned by the context: not released here
  size_t rank = 0;
  check(g_api->GetDimensionsCount(info, &rank));
  out->dims.assign(rank, 0);
  if (rank) check(g_api->GetDimensions(info, out->dims.data(), rank));
  std::vector<const char*> sym(rank, nullptr);
  if (rank) check(g_api->GetSymbolicDimensions(info, sym.data(), rank));
  out->symbols.clear();
  for (const char* p : sym) out->symbols.emplace_back(p ? p : "");
  return true;
}

// The output's symbolic dims: where a dim is unknown (-1), the input's symbol when there is
// one, else a fresh name. An unknown dim without a symbol would reach onnxruntime as the
// value -1, which it then treats as known (a Shape of the output folds to -1).
std::vector<std::string> symbols_for(const std::vector<int64_t>& dims,
                                     const std::vector<std::string>& given) {
  static std::atomic<int64_t> fresh{0};
  std::vector<std::string> out(dims.size());
  for (size_t i = 0; i < dims.size(); ++i) {
    if (dims[i] >= 0) continue;
    out[i] = i < given.size() && !given[i].empty()
                 ? given[i]
                 : "rectonnx_dim_" + std::to_string(fresh.fetch_add(1));
  }
  return out;
}

void set_output(OrtShapeInferContext* ctx, const std::vector<int64_t>& dims,
                const std::vector<std::string>& given) {
  std::vector<std::string> names = symbols_for(dims, given);
  std::vector<const char*> sym;
  for (const std::string& n : names) sym.push_back(n.c_str());
  OrtTensorTypeAndShapeInfo* info = nullptr;
  check(g_api->CreateTensorTypeAndShapeInfo(&info));
  std::unique_ptr<OrtTensorTypeAndShapeInfo, void (*)(OrtTensorTypeAndShapeInfo*)> hold(
      info, [](OrtTensorTypeAndShapeInfo* p) { g_api->ReleaseTensorTypeAndShapeInfo(p); });
  check(g_api->SetTensorElementType(info, ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT));
  check(g_api->SetDimensions(info, dims.data(), dims.size()));
  check(g_api->SetSymbolicDimensions(info, sym.data(), sym.size()));
  check(g_api->ShapeInferContext_SetOutputTypeShape(ctx, 0, info));
}

OrtStatus* ORT_API_CALL infer_shape(const OrtCustomOp* op, OrtShapeInferContext* ctx) {
  const OpDef* d = def(op);
  return guarded(std::string(kDomain) + " " + d->name, [&] {
    Shape x, w;
    if (d->kind == Kind::kGather) {  // (N, C, M): M from the index
      Shape idx;
      if (!input_shape(ctx, 0, &x) || x.dims.size() < 3 || !input_shape(ctx, 1, &idx) ||
          idx.dims.size() != 2)
        return;
      set_output(ctx, {x.dims[0], x.dims[1], idx.dims[1]}, {x.symbols[0], x.symbols[1], ""});
      return;
    }
    if (!input_shape(ctx, 0, &x) || x.dims.size() != 4) return;  // nothing to infer from
    std::vector<int64_t> ks, st, pads, dil;
    const bool given = shape_attr(ctx, "kernel_shape", ORT_OP_ATTR_INTS, &ks);
    shape_attr(ctx, "strides", ORT_OP_ATTR_INTS, &st);
    shape_attr(ctx, "pads", ORT_OP_ATTR_INTS, &pads);
    shape_attr(ctx, "dilations", ORT_OP_ATTR_INTS, &dil);
    int64_t channels = -1;
    if (d->kind == Kind::kConv) {
      if (!input_shape(ctx, 1, &w) || w.dims.size() != 4) return;
      if (!given) ks = {w.dims[2], w.dims[3]};
      channels = w.dims[0];
    }
    if (ks.size() != 2 || ks[0] <= 0 || ks[1] <= 0) return;  // the kernel refuses it
    rectonnx::Window win = rectonnx::Window::from_lists(
        ks, st, pads, dil, d->kind == Kind::kConv ? shape_int(ctx, "group", 1) : 1,
        shape_int(ctx, "offset_group", 1), shape_int(ctx, "upsample_offsets", 0),
        shape_int(ctx, "channels_last", 0));
    const size_t ca = size_t(win.channel_axis()), ra = size_t(win.row_axis());
    const int64_t xc = x.dims[ca];
    if (d->kind == Kind::kSample) channels = xc > 0 ? xc * win.taps() : -1;
    if (d->kind == Kind::kSum) channels = xc > 0 ? xc / win.taps() : -1;
    std::vector<int64_t> out{x.dims[0], -1, -1, -1};
    out[ca] = channels;
    if (x.dims[ra] > 0 && x.dims[ra + 1] > 0)
      win.out_size(x.dims[ra], x.dims[ra + 1], &out[ra], &out[ra + 1]);
    set_output(ctx, out, {x.symbols[0], "", "", ""});
  });
}

const char* ORT_API_CALL get_name(const OrtCustomOp* op) { return def(op)->name; }
const char* ORT_API_CALL get_ep(const OrtCustomOp*) { return nullptr; }  // CPU
ONNXTensorElementDataType ORT_API_CALL float_type(const OrtCustomOp*, size_t) {
  return ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT;
}
ONNXTensorElementDataType ORT_API_CALL input_type(const OrtCustomOp* op, size_t i) {
  return def(op)->kind == Kind::kGather && i == 1 ? ONNX_TENSOR_ELEMENT_DATA_TYPE_INT32
                                                 : ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT;
}
size_t ORT_API_CALL input_count(const OrtCustomOp* op) {
  const Kind k = def(op)->kind;
  return k == Kind::kConv ? 4 : k == Kind::kGather || k == Kind::kSum ? 3 : 2;
}
size_t ORT_API_CALL output_count(const OrtCustomOp*) { return 1; }
OrtCustomOpInputOutputCharacteristic ORT_API_CALL input_char(const OrtCustomOp* op, size_t i) {
  const Kind k = def(op)->kind;
  return (k == Kind::kConv && i == 3) || (k == Kind::kSum && i == 2) ? INPUT_OUTPUT_OPTIONAL
                                                                     : INPUT_OUTPUT_REQUIRED;
}
OrtCustomOpInputOutputCharacteristic ORT_API_CALL output_char(const OrtCustomOp*, size_t) {
  return INPUT_OUTPUT_REQUIRED;
}
OrtMemType ORT_API_CALL input_mem(const OrtCustomOp*, size_t) { return OrtMemTypeDefault; }
int ORT_API_CALL variadic_arity(const OrtCustomOp*) { return 1; }
int ORT_API_CALL variadic_homogeneity(const OrtCustomOp*) { return 1; }
int ORT_API_CALL start_version(const OrtCustomOp*) { return 1; }
int ORT_API_CALL end_version(const OrtCustomOp*) { return 1; }

OpDef make_def(Kind kind, const char* name) {
  OpDef d;
  std::memset(&d, 0, sizeof d);
  OrtCustomOp& op = d.op;
  op.version = kApiVersion;
  op.CreateKernel = nullptr;
  op.GetName = get_name;
  op.GetExecutionProviderType = get_ep;
  op.GetInputType = input_type;
  op.GetInputTypeCount = input_count;
  op.GetOutputType = float_type;
  op.GetOutputTypeCount = output_count;
  op.KernelCompute = nullptr;
  op.KernelDestroy = destroy;
  op.GetInputCharacteristic = input_char;
  op.GetOutputCharacteristic = output_char;
  op.GetInputMemoryType = input_mem;
  op.GetVariadicInputMinArity = variadic_arity;
  op.GetVariadicInputHomogeneity = variadic_homogeneity;
  op.GetVariadicOutputMinArity = variadic_arity;
  op.GetVariadicOutputHomogeneity = variadic_homogeneity;
  op.CreateKernelV2 = create_kernel;
  op.KernelComputeV2 = compute;
  op.InferOutputShapeFn = infer_shape;
  op.GetStartVersion = start_version;
  op.GetEndVersion = end_version;
  d.kind = kind;
  d.name = name;
  return d;
}

OpDef g_conv = make_def(Kind::kConv, "RectConv");
OpDef g_sample = make_def(Kind::kSample, "RectSample");
OpDef g_gather = make_def(Kind::kGather, "RectGather");
OpDef g_sum = make_def(Kind::kSum, "RectSum");

std::mutex g_domains_mu;
struct DomainList {
  std::vector<OrtCustomOpDomain*> domains;
  ~DomainList() {
    if (g_api)
      for (OrtCustomOpDomain* d : domains) g_api->ReleaseCustomOpDomain(d);
  }
} g_domains;

}  // namespace

extern "C" __attribute__((visibility("default"))) OrtStatus* ORT_API_CALL
RegisterCustomOps(OrtSessionOptions* options, const OrtApiBase* api_base) {
  const OrtApi* api = api_base->GetApi(kApiVersion);
  if (api == nullptr) {
    // too old a runtime for this library: say so through the oldest API there is
    const OrtApi* any = api_base->GetApi(1);
    return any ? any->CreateStatus(ORT_FAIL, "the rectonnx kernels need onnxruntime >= 1.17")
               : nullptr;
  }
  g_api = api;
  OrtCustomOpDomain* domain = nullptr;
  if (OrtStatus* st = api->CreateCustomOpDomain(kDomain, &domain)) return st;
  {
    std::lock_guard<std::mutex> lock(g_domains_mu);
    g_domains.domains.push_back(domain);
  }
  if (OrtStatus* st = api->CustomOpDomain_Add(domain, &g_conv.op)) return st;
  if (OrtStatus* st = api->CustomOpDomain_Add(domain, &g_sample.op)) return st;
  if (OrtStatus* st = api->CustomOpDomain_Add(domain, &g_gather.op)) return st;
  if (OrtStatus* st = api->CustomOpDomain_Add(domain, &g_sum.op)) return st;
  return api->AddCustomOpDomain(options, domain);
}

// For a test: how many sampling plans this library has built so far.
extern "C" __attribute__((visibility("default"))) int64_t RectonnxKernelsPlansBuilt() {
  return rectonnx::plans_built();
}

// For a C++ application or a test: the kernels' instruction set.
extern "C" __attribute__((visibility("default"))) const char* RectonnxKernelsInfo() {
  static std::string s = std::string("rectonnx kernels (onnxruntime face), isa ") + rectonnx::isa();
  return s.c_str();
}
