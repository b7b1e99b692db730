// What tch does not expose, for `src/autograd.rs`: an autograd node whose forward and backward
// passes are Rust functions (libtorch's torch::autograd::Function, the C++ form of PyTorch's
// torch.autograd.Function), so that a layer can keep for its backward pass only the tensors it chooses
// and recompute the rest; a convolution's backward pass (at::convolution_backward, the input's gradient
// optional); instance normalisation's backward pass from its output (at::native_group_norm_backward);
// and the leaky ReLU of any slope in place (tch's has the slope 0.01).
//
// Tensors cross as tch's handles (`at::Tensor*`, each owned by whoever receives it). The Rust functions
// report failure by returning a negative count; the message is theirs to keep (`xs_last_error`), and
// the node throws it as a C++ exception, which the autograd engine hands to the caller of backward.
#include <ATen/ATen.h>
#include <torch/csrc/autograd/custom_function.h>

#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;
typedef at::Tensor *tensor;

// forward(inputs, n_in, outputs, n_out, saved, max_saved): fills n_out outputs and up to max_saved
// intermediates to keep, returns how many it kept (or < 0 on failure).
typedef int64_t (*forward_fn)(tensor *, int64_t, tensor *, int64_t, tensor *, int64_t);
// backward(kept, n_kept, grads, n_grads, grad_inputs, n_in): kept is the inputs, then the outputs,
// then the intermediates; fills n_in gradients (null for none), returns >= 0 (or < 0).
typedef int64_t (*backward_fn)(tensor *, int64_t, tensor *, int64_t, tensor *, int64_t);
// The message of the last failure on this thread, from the Rust side.
typedef const char *(*error_fn)();

namespace {

const int64_t MAX_SAVED = 16;

std::vector<tensor> handles(at::TensorList ts) {
  std::vector<tensor> out;
  out.reserve(ts.size());
  for (const auto &t : ts) out.push_back(new at::Tensor(t));
  return out;
}

at::Tensor take(tensor p) {
  if (p == nullptr) return at::Tensor();
  at::Tensor t = *p;
  delete p;
  return t;
}

struct RustFunction : public torch::autograd::Function<RustFunction> {
  static variable_list forward(AutogradContext *ctx, int64_t n_out, int64_t fwd, int64_t bwd, int64_t err,
                               at::TensorList inputs) {
    auto in = handles(inputs);
    std::vector<tensor> out(n_out, nullptr), saved(MAX_SAVED, nullptr);
    int64_t n_saved =
        reinterpret_cast<forward_fn>(fwd)(in.data(), (int64_t)in.size(), out.data(), n_out, saved.data(), MAX_SAVED);
    if (n_saved < 0) {
      for (auto p : out) take(p);
      for (auto p : saved) take(p);
      throw std::runtime_error(reinterpret_cast<error_fn>(err)());
    }
    variable_list outputs;
    for (auto p : out) outputs.push_back(take(p));
    variable_list keep(inputs.begin(), inputs.end());
    keep.insert(keep.end(), outputs.begin(), outputs.end());
    for (int64_t i = 0; i < n_saved; i++) keep.push_back(take(saved[i]));
    ctx->save_for_backward(keep);
    ctx->saved_data["bwd"] = bwd;
    ctx->saved_data["err"] = err;
    ctx->saved_data["n_in"] = (int64_t)inputs.size();
    return outputs;
  }

  static variable_list backward(AutogradContext *ctx, variable_list grads) {
    auto kept = handles(ctx->get_saved_variables());
    auto g = handles(grads);
    int64_t n_in = ctx->saved_data["n_in"].toInt();
    std::vector<tensor> gi(n_in, nullptr);
    int64_t rc = reinterpret_cast<backward_fn>(ctx->saved_data["bwd"].toInt())(
        kept.data(), (int64_t)kept.size(), g.data(), (int64_t)g.size(), gi.data(), n_in);
    if (rc < 0) {
      for (auto p : gi) take(p);
      throw std::runtime_error(reinterpret_cast<error_fn>(ctx->saved_data["err"].toInt())());
    }
    // One gradient per argument of forward: none for the four integers, then one per input.
    variable_list out(4);
    for (auto p : gi) out.push_back(take(p));
    return out;
  }
};

}  // namespace

// A malloc'd copy of an exception's message, for an FFI call's *error (the Rust side frees it); null
// where malloc fails. Also used by src/winograd4x4.cpp.
char *xs_copy_message(const char *m) {
  size_t n = strlen(m) + 1;
  char *c = static_cast<char *>(malloc(n));
  if (c != nullptr) memcpy(c, m, n);
  return c;
}

extern "C" {

// Applies the node to n_in inputs; fills n_out outputs. Returns 0, or -1 with *error set (malloc'd).
int xs_custom_apply(forward_fn fwd, backward_fn bwd, error_fn err, tensor *inputs, int64_t n_in, tensor *outputs,
                    int64_t n_out, char **error) {
  try {
    variable_list in;
    for (int64_t i = 0; i < n_in; i++) in.push_back(*inputs[i]);
    // A TensorList, not a vector: libtorch's Function counts the tensors of a TensorList argument as
    // inputs (a vector would pass as one opaque argument, and the node would record no graph).
    auto out = RustFunction::apply(n_out, reinterpret_cast<int64_t>(fwd), reinterpret_cast<int64_t>(bwd),
                                   reinterpret_cast<int64_t>(err), at::TensorList(in));
    for (int64_t i = 0; i < n_out; i++) outputs[i] = new at::Tensor(out[i]);
    return 0;
  } catch (const std::exception &e) {
    *error = xs_copy_message(e.what());
    return -1;
  }
}

// The gradients of a 2-D convolution of `input` with `weight` (one group, dilation 1, the same stride,
// padding and output padding on both axes; `transposed`: a transposed convolution, weight [Ci, Co, k,
// k]) given the output's gradient: the input's where `need_input` (else null), the weight's and the
// bias's. Returns 0, or -1 with *error set (malloc'd).
int xs_conv_backward(tensor grad_output, tensor input, tensor weight, int64_t stride, int64_t padding,
                     int64_t output_padding, int transposed, int need_input, tensor *grad_input,
                     tensor *grad_weight, tensor *grad_bias, char **error) {
  try {
    int64_t bias = weight->size(transposed ? 1 : 0);
    auto r = at::convolution_backward(*grad_output, *input, *weight, at::OptionalIntArrayRef({bias}),
                                      {stride, stride}, {padding, padding}, {1, 1}, transposed != 0,
                                      {output_padding, output_padding}, 1, {need_input != 0, true, true});
    *grad_input = need_input ? new at::Tensor(std::get<0>(r)) : nullptr;
    *grad_weight = new at::Tensor(std::get<1>(r));
    *grad_bias = new at::Tensor(std::get<2>(r));
    return 0;
  } catch (const std::exception &e) {
    *error = xs_copy_message(e.what());
    return -1;
  }
}

// Instance normalisation's input gradient from its output `y` [N, C, H, W] and inverse deviation
// `rstd` [N, C], in one pass: libtorch's fused group-norm backward over the N C channels as one image
// (one group each), given y as the input with mean 0 and deviation 1, and rstd as the per-channel
// weight, computes rstd (g - mean(g) - y mean(g y)) over each channel of each image. Returns 0, or -1
// with *error set (malloc'd).
int xs_instance_norm_backward(tensor grad_output, tensor y, tensor rstd, tensor *grad_input, char **error) {
  try {
    int64_t nc = y->size(0) * y->size(1), hw = y->numel() / nc;
    auto zeros = at::zeros({1, nc}, rstd->options());
    auto ones = at::ones({1, nc}, rstd->options());
    auto r = at::native_group_norm_backward(grad_output->contiguous().view({1, nc, hw}), y->contiguous().view({1, nc, hw}),
                                            zeros, ones, rstd->reshape({nc}), 1, nc, hw, nc, {true, false, false});
    *grad_input = new at::Tensor(std::get<0>(r).view(y->sizes()));
    return 0;
  } catch (const std::exception &e) {
    *error = xs_copy_message(e.what());
    return -1;
  }
}

// x.leaky_relu_(slope): libtorch's leaky ReLU in place, recorded by autograd (its node keeps the
// result). Returns 0, or -1 with *error set (malloc'd).
int xs_leaky_relu_(tensor x, double slope, char **error) {
  try {
    at::leaky_relu_(*x, slope);
    return 0;
  } catch (const std::exception &e) {
    *error = xs_copy_message(e.what());
    return -1;
  }
}

void xs_free_error(char *error) { free(error); }
}
