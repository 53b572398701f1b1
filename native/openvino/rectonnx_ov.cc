// OpenVINO extension for the rectonnx kernels: operations RectConv, RectSample, RectSum and
// RectGather
// (opset "rectonnx") with their CPU evaluation, and the ONNX frontend's conversion of the
// "ai.rectonnx" nodes into them. Load: Core.add_extension(path) (Python) or
// ov::Core::add_extension(path) (C++), before read_model.
//
// The kernel (and its sampling plan) is built at the first inference and kept: where the
// weight / bias / offsets are the model's constants it is never rebuilt; otherwise it is
// rebuilt only when their contents change. The loops run on OpenVINO's TBB threads (the
// stream's arena: INFERENCE_NUM_THREADS).
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <memory>
#include <string>
#include <vector>

#include "openvino/core/extension.hpp"
#include "openvino/core/op_extension.hpp"
#include "openvino/frontend/extension/conversion.hpp"
#include "openvino/frontend/onnx/extension/conversion.hpp"
#include "openvino/op/constant.hpp"
#include "openvino/op/op.hpp"
#include "rectonnx/kernels.h"

namespace {

constexpr const char* kDomain = "ai.rectonnx";

class TbbParallel final : public rectonnx::Parallel {
 public:
  void run(size_t n, void (*fn)(void*, size_t), void* data) const override {
    if (n <= 1) {
      for (size_t i = 0; i < n; ++i) fn(data, i);
      return;
    }
    tbb::parallel_for(tbb::blocked_range<size_t>(0, n), [&](const tbb::blocked_range<size_t>& r) {
      for (size_t i = r.begin(); i != r.end(); ++i) fn(data, i);
    });
  }
};

struct Attributes {
  std::vector<int64_t> kernel_shape, strides, pads, dilations;
  int64_t group = 1, offset_group = 1, upsample_offsets = 0, channels_last = 0;
  std::string activation;  // RectConv's (the others refuse one): rectonnx::Activation
  std::vector<float> activation_params;

  void visit(ov::AttributeVisitor& v) {
    v.on_attribute("kernel_shape", kernel_shape);
    v.on_attribute("strides", strides);
    v.on_attribute("pads", pads);
    v.on_attribute("dilations", dilations);
    v.on_attribute("group", group);
    v.on_attribute("offset_group", offset_group);
    v.on_attribute("upsample_offsets", upsample_offsets);
    v.on_attribute("channels_last", channels_last);
    v.on_attribute("activation", activation);
    v.on_attribute("activation_params", activation_params);
  }
  // The window; kernel_shape from the weight where the node does not give it.
  rectonnx::Window window(const std::vector<int64_t>& wshape) const {
    std::vector<int64_t> ks = kernel_shape;
    if (ks.empty() && wshape.size() == 4) ks = {wshape[2], wshape[3]};
    rectonnx::Window w = rectonnx::Window::from_lists(ks, strides, pads, dilations, group,
                                                      offset_group, upsample_offsets,
                                                      channels_last);
    w.set_activation(activation, activation_params);
    return w;
  }
};

rectonnx::TensorView view(const ov::Tensor& t) {
  rectonnx::TensorView v;
  if (t.get_element_type() != ov::element::f32)
    throw rectonnx::KernelError("the rectonnx kernels take float32 tensors only");
  for (size_t d : t.get_shape()) v.shape.push_back(int64_t(d));
  v.data = t.data<const float>();
  return v;
}

bool is_constant(const ov::Output<ov::Node>& o) {
  return ov::as_type_ptr<ov::op::v0::Constant>(o.get_node_shared_ptr()) != nullptr;
}

// Output spatial dims from a partial input shape (dynamic where the input's are).
void spatial(const rectonnx::Window& w, const ov::PartialShape& x, ov::Dimension* h,
             ov::Dimension* wd) {
  *h = ov::Dimension::dynamic();
  *wd = ov::Dimension::dynamic();
  const size_t r = size_t(w.row_axis());
  if (x.rank().is_static() && x.size() == 4 && x[r].is_static() && x[r + 1].is_static()) {
    int64_t oh = 0, ow = 0;
    w.out_size(x[r].get_length(), x[r + 1].get_length(), &oh, &ow);
    *h = oh;
    *wd = ow;
  }
}

// (N, C, H, W), or (N, H, W, C) for a channels-last window
ov::PartialShape layout(const rectonnx::Window& w, ov::Dimension b, ov::Dimension c,
                        ov::Dimension h, ov::Dimension wd) {
  return w.channels_last ? ov::PartialShape{b, h, wd, c} : ov::PartialShape{b, c, h, wd};
}

// The channel dim of a partial input shape in the window's layout (dynamic if unknown)
ov::Dimension in_channels(const rectonnx::Window& w, const ov::PartialShape& x) {
  if (!x.rank().is_static() || x.size() != 4) return ov::Dimension::dynamic();
  return x[size_t(w.channel_axis())];
}

// What every rectonnx operation shares: a kernel cache its clones share (the kernel and its
// plan built once), the constant_ flag (weights and offsets are the model's constants) and
// evaluate's frame, which reports a kernel's error with the op and node named. Derived
// supplies compute(outputs, inputs).
template <class Derived, class Kernel>
class KernelOp : public ov::op::Op {
 public:
  using ov::op::Op::Op;
  bool has_evaluate() const override { return true; }
  bool evaluate(ov::TensorVector& outputs, const ov::TensorVector& inputs) const override {
    try {
      static_cast<const Derived*>(this)->compute(outputs, inputs);
    } catch (const rectonnx::KernelError& e) {
      OPENVINO_THROW(std::string(kDomain) + " " + get_type_name() + " '" + get_friendly_name() +
                     "': " + e.what());
    }
    return true;
  }

 protected:
  // A copy of this node on new inputs that shares the built kernel
  template <class... A>
  std::shared_ptr<ov::Node> clone(A&&... args) const {
    auto n = std::make_shared<Derived>(std::forward<A>(args)...);
    n->cache_ = cache_;
    return n;
  }
  // The output tensor shaped as the kernel says, for the kernel to write
  static float* shaped(ov::Tensor& y, const std::vector<int64_t>& shape) {
    y.set_shape(ov::Shape(shape.begin(), shape.end()));
    return y.data<float>();
  }

  bool constant_ = false;
  std::shared_ptr<rectonnx::KernelCache<Kernel>> cache_ =
      std::make_shared<rectonnx::KernelCache<Kernel>>();
};

class RectConv : public KernelOp<RectConv, rectonnx::RectConv> {
 public:
  OPENVINO_OP("RectConv", "rectonnx");
  RectConv() = default;
  RectConv(const ov::OutputVector& args, const Attributes& attrs)
      : KernelOp(args), attrs_(attrs) {
    constructor_validate_and_infer_types();
  }
  void validate_and_infer_types() override {
    NODE_VALIDATION_CHECK(this, get_input_size() == 3 || get_input_size() == 4,
                          "RectConv takes X, W, offsets and optionally B");
    const ov::PartialShape& ws = get_input_partial_shape(1);
    const ov::PartialShape& xs = get_input_partial_shape(0);
    std::vector<int64_t> wshape;
    if (ws.is_static())
      for (const auto& d : ws) wshape.push_back(d.get_length());
    ov::Dimension b = ov::Dimension::dynamic(), o = ov::Dimension::dynamic(), h, w;
    rectonnx::Window win;
    try {
      win = attrs_.window(wshape);
      spatial(win, xs, &h, &w);
    } catch (const rectonnx::KernelError& e) {
      NODE_VALIDATION_CHECK(this, false, e.what());
    }
    if (xs.rank().is_static() && xs.size() == 4) b = xs[0];
    if (ws.rank().is_static() && ws.size() == 4) o = ws[0];
    constant_ = is_constant(input_value(1)) && is_constant(input_value(2)) &&
                (get_input_size() < 4 || is_constant(input_value(3)));
    set_output_type(0, get_input_element_type(0), layout(win, b, o, h, w));
  }
  std::shared_ptr<ov::Node> clone_with_new_inputs(const ov::OutputVector& args) const override {
    return clone(args, attrs_);
  }
  bool visit_attributes(ov::AttributeVisitor& v) override {
    attrs_.visit(v);
    return true;
  }
  void compute(ov::TensorVector& outputs, const ov::TensorVector& inputs) const {
    rectonnx::TensorView x = view(inputs[0]), wt = view(inputs[1]), off = view(inputs[2]), b;
    const bool has_b = inputs.size() > 3;
    if (has_b) b = view(inputs[3]);
    const rectonnx::Window win = attrs_.window(wt.shape);
    int64_t c = 0, h = 0, w = 0;
    win.input_dims(x.shape, &c, &h, &w);
    if (has_b && (b.shape.size() != 1 || wt.shape.empty() || b.shape[0] != wt.shape[0]))
      throw rectonnx::KernelError("the bias must be 1D with one value per output channel");
    auto k = cache_->get_or_make(
        {c, h, w}, {&wt, has_b ? &b : nullptr, &off},
        [&] { return rectonnx::RectConv(win, c, h, w, wt, has_b ? b.data : nullptr, off); },
        constant_);
    k->run(x.data, x.shape[0], shaped(outputs[0], k->output_shape(x.shape[0])), TbbParallel());
  }

 private:
  Attributes attrs_;
};

class RectSample : public KernelOp<RectSample, rectonnx::RectSample> {
 public:
  OPENVINO_OP("RectSample", "rectonnx");
  RectSample() = default;
  RectSample(const ov::OutputVector& args, const Attributes& attrs)
      : KernelOp(args), attrs_(attrs) {
    constructor_validate_and_infer_types();
  }
  void validate_and_infer_types() override {
    NODE_VALIDATION_CHECK(this, get_input_size() == 2, "RectSample takes X and offsets");
    NODE_VALIDATION_CHECK(this, attrs_.kernel_shape.size() == 2, "RectSample needs kernel_shape");
    NODE_VALIDATION_CHECK(this, attrs_.group == 1, "RectSample has no group");
    const ov::PartialShape& xs = get_input_partial_shape(0);
    ov::Dimension b = ov::Dimension::dynamic(), c = ov::Dimension::dynamic(), h, w;
    try {
      spatial(attrs_.window({}), xs, &h, &w);
    } catch (const rectonnx::KernelError& e) {
      NODE_VALIDATION_CHECK(this, false, e.what());
    }
    if (xs.rank().is_static() && xs.size() == 4) {
      b = xs[0];
      if (xs[1].is_static())
        c = xs[1].get_length() * attrs_.kernel_shape[0] * attrs_.kernel_shape[1];
    }
    constant_ = is_constant(input_value(1));
    set_output_type(0, get_input_element_type(0), ov::PartialShape{b, c, h, w});
  }
  std::shared_ptr<ov::Node> clone_with_new_inputs(const ov::OutputVector& args) const override {
    return clone(args, attrs_);
  }
  bool visit_attributes(ov::AttributeVisitor& v) override {
    attrs_.visit(v);
    return true;
  }
  void compute(ov::TensorVector& outputs, const ov::TensorVector& inputs) const {
    rectonnx::TensorView x = view(inputs[0]), off = view(inputs[1]);
    rectonnx::check_input(x.shape, -1, "X");
    auto k = cache_->get_or_make(
        {x.shape[1], x.shape[2], x.shape[3]}, {&off},
        [&] {
          return rectonnx::RectSample(attrs_.window({}), x.shape[1], x.shape[2], x.shape[3],
                                      off);
        },
        constant_);
    k->run(x.data, x.shape[0], shaped(outputs[0], k->output_shape(x.shape[0])), TbbParallel());
  }

 private:
  Attributes attrs_;
};

class RectSum : public KernelOp<RectSum, rectonnx::RectSum> {
 public:
  OPENVINO_OP("RectSum", "rectonnx");
  RectSum() = default;
  RectSum(const ov::OutputVector& args, const Attributes& attrs)
      : KernelOp(args), attrs_(attrs) {
    constructor_validate_and_infer_types();
  }
  void validate_and_infer_types() override {
    NODE_VALIDATION_CHECK(this, get_input_size() == 2 || get_input_size() == 3,
                          "RectSum takes X, offsets and optionally B");
    NODE_VALIDATION_CHECK(this, attrs_.kernel_shape.size() == 2, "RectSum needs kernel_shape");
    NODE_VALIDATION_CHECK(this, attrs_.group == 1, "RectSum has no group");
    const ov::PartialShape& xs = get_input_partial_shape(0);
    ov::Dimension b = ov::Dimension::dynamic(), c = ov::Dimension::dynamic(), h, w;
    rectonnx::Window win;
    try {
      win = attrs_.window({});
      spatial(win, xs, &h, &w);
    } catch (const rectonnx::KernelError& e) {
      NODE_VALIDATION_CHECK(this, false, e.what());
    }
    if (xs.rank().is_static() && xs.size() == 4) {
      b = xs[0];
      const int64_t K = attrs_.kernel_shape[0] * attrs_.kernel_shape[1];
      const ov::Dimension xc = in_channels(win, xs);
      if (xc.is_static() && K > 0) c = xc.get_length() / K;
    }
    constant_ = is_constant(input_value(1)) &&
                (get_input_size() < 3 || is_constant(input_value(2)));
    set_output_type(0, get_input_element_type(0), layout(win, b, c, h, w));
  }
  std::shared_ptr<ov::Node> clone_with_new_inputs(const ov::OutputVector& args) const override {
    return clone(args, attrs_);
  }
  bool visit_attributes(ov::AttributeVisitor& v) override {
    attrs_.visit(v);
    return true;
  }
  void compute(ov::TensorVector& outputs, const ov::TensorVector& inputs) const {
    rectonnx::TensorView x = view(inputs[0]), off = view(inputs[1]), bias;
    const bool has_b = inputs.size() > 2;
    if (has_b) bias = view(inputs[2]);
    const rectonnx::Window win = attrs_.window({});
    int64_t c = 0, h = 0, w = 0;
    win.input_dims(x.shape, &c, &h, &w);
    const int64_t K = win.taps();
    if (has_b && (bias.shape.size() != 1 || K <= 0 || bias.shape[0] * K != c))
      throw rectonnx::KernelError("the bias must be 1D with one value per output channel");
    auto k = cache_->get_or_make(
        {c, h, w}, {&off, has_b ? &bias : nullptr},
        [&] { return rectonnx::RectSum(win, c, h, w, has_b ? bias.data : nullptr, off); },
        constant_);
    k->run(x.data, x.shape[0], shaped(outputs[0], k->output_shape(x.shape[0])), TbbParallel());
  }

 private:
  Attributes attrs_;
};

// An int32 tensor's view: its bytes held as the TensorView's data (RectGather reads int32).
rectonnx::TensorView view_int32(const ov::Tensor& t) {
  rectonnx::TensorView v;
  if (t.get_element_type() != ov::element::i32)
    throw rectonnx::KernelError("RectGather's index must be int32");
  for (size_t d : t.get_shape()) v.shape.push_back(int64_t(d));
  v.data = reinterpret_cast<const float*>(t.data<const int32_t>());
  return v;
}

class RectGather : public KernelOp<RectGather, rectonnx::RectGather> {
 public:
  OPENVINO_OP("RectGather", "rectonnx");
  RectGather() = default;
  explicit RectGather(const ov::OutputVector& args) : KernelOp(args) {
    constructor_validate_and_infer_types();
  }
  void validate_and_infer_types() override {
    NODE_VALIDATION_CHECK(this, get_input_size() == 3, "RectGather takes X, index and weight");
    NODE_VALIDATION_CHECK(this, get_input_element_type(1) == ov::element::i32,
                          "RectGather's index must be int32");
    const ov::PartialShape& xs = get_input_partial_shape(0);
    const ov::PartialShape& is = get_input_partial_shape(1);
    ov::Dimension b = ov::Dimension::dynamic(), c = ov::Dimension::dynamic(),
                  m = ov::Dimension::dynamic();
    if (xs.rank().is_static()) {
      NODE_VALIDATION_CHECK(this, xs.size() >= 3, "RectGather's X must be (N, C, ...)");
      b = xs[0];
      c = xs[1];
    }
    if (is.rank().is_static() && is.size() == 2) m = is[1];
    constant_ = is_constant(input_value(1)) && is_constant(input_value(2));
    set_output_type(0, get_input_element_type(0), ov::PartialShape{b, c, m});
  }
  std::shared_ptr<ov::Node> clone_with_new_inputs(const ov::OutputVector& args) const override {
    return clone(args);
  }
  bool visit_attributes(ov::AttributeVisitor&) override { return true; }
  void compute(ov::TensorVector& outputs, const ov::TensorVector& inputs) const {
    rectonnx::TensorView x = view(inputs[0]), index = view_int32(inputs[1]),
                         weight = view(inputs[2]);
    if (x.shape.size() < 3) throw rectonnx::KernelError("X must be (N, C, ...)");
    int64_t length = 1;
    for (size_t i = 2; i < x.shape.size(); ++i) length *= x.shape[i];
    auto k = cache_->get_or_make(
        {length}, {&index, &weight},
        [&] { return rectonnx::RectGather(length, index, weight); }, constant_);
    k->run(x.data, x.shape[0], x.shape[1],
           shaped(outputs[0], k->output_shape(x.shape[0], x.shape[1])), TbbParallel());
  }

};

ov::OutputVector convert_gather(const ov::frontend::NodeContext& ctx);

Attributes read(const ov::frontend::NodeContext& ctx) {
  Attributes a;
  a.kernel_shape = ctx.get_attribute<std::vector<int64_t>>("kernel_shape", {});
  a.strides = ctx.get_attribute<std::vector<int64_t>>("strides", {});
  a.pads = ctx.get_attribute<std::vector<int64_t>>("pads", {});
  a.dilations = ctx.get_attribute<std::vector<int64_t>>("dilations", {});
  a.group = ctx.get_attribute<int64_t>("group", 1);
  a.offset_group = ctx.get_attribute<int64_t>("offset_group", 1);
  a.upsample_offsets = ctx.get_attribute<int64_t>("upsample_offsets", 0);
  a.channels_last = ctx.get_attribute<int64_t>("channels_last", 0);
  a.activation = ctx.get_attribute<std::string>("activation", "");
  // the ONNX frontend keeps a float list as double or float, by its version
  if (ctx.has_attribute("activation_params")) {
    const ov::Any v = ctx.get_attribute_as_any("activation_params");
    if (v.is<std::vector<double>>()) {
      for (double d : v.as<std::vector<double>>()) a.activation_params.push_back(float(d));
    } else if (v.is<std::vector<float>>()) {
      a.activation_params = v.as<std::vector<float>>();
    } else {
      throw rectonnx::KernelError("attribute 'activation_params' must be floats");
    }
  }
  return a;
}

// The node's inputs, an omitted optional one ("") left out.
ov::OutputVector inputs(const ov::frontend::NodeContext& ctx) {
  ov::OutputVector in;
  for (size_t i = 0; i < ctx.get_input_size(); ++i) {
    ov::Output<ov::Node> o = ctx.get_input(int(i));
    if (o.get_node() == nullptr || std::string(o.get_node()->get_type_name()) == "NullNode")
      continue;
    in.push_back(o);
  }
  return in;
}

template <class Op>
ov::OutputVector convert(const ov::frontend::NodeContext& ctx) {
  auto node = std::make_shared<Op>(inputs(ctx), read(ctx));
  node->set_friendly_name(ctx.get_name());
  return {node->output(0)};
}

ov::OutputVector convert_gather(const ov::frontend::NodeContext& ctx) {
  auto node = std::make_shared<RectGather>(inputs(ctx));
  node->set_friendly_name(ctx.get_name());
  return {node->output(0)};
}

}  // namespace

OPENVINO_CREATE_EXTENSIONS(std::vector<ov::Extension::Ptr>(
    {std::make_shared<ov::OpExtension<RectConv>>(),
     std::make_shared<ov::OpExtension<RectSample>>(),
     std::make_shared<ov::OpExtension<RectGather>>(),
     std::make_shared<ov::OpExtension<RectSum>>(),
     std::make_shared<ov::frontend::onnx::ConversionExtension>("RectConv", kDomain,
                                                               convert<RectConv>),
     std::make_shared<ov::frontend::onnx::ConversionExtension>("RectSample", kDomain,
                                                               convert<RectSample>),
     std::make_shared<ov::frontend::onnx::ConversionExtension>("RectGather", kDomain,
                                                               convert_gather),
     std::make_shared<ov::frontend::onnx::ConversionExtension>("RectSum", kDomain,
                                                               convert<RectSum>)}));
