//! Autograd nodes whose forward and backward passes are Rust functions (`Node`), a convolution's
//! backward pass (`conv_backward`), instance normalisation's from its output
//! (`instance_norm_backward`) and the leaky ReLU of any slope in place (`leaky_relu_`): what tch does
//! not expose, through
//! `src/autograd.cpp` (libtorch's `torch::autograd::Function`, the C++ form of PyTorch's
//! `torch.autograd.Function`). A node keeps for its backward pass only what its forward pass chooses
//! (`Node::forward`'s second list, beside the inputs and outputs, which are always kept), so a layer
//! can recompute a cheap intermediate instead of having autograd keep it. Both passes run without a
//! graph. A panic in either is caught and raised as a libtorch error (in backward, from the call that
//! runs it).

use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use tch::Tensor;
use torch_sys::C_tensor;

type Handle = *mut C_tensor;
type Pass = extern "C" fn(*mut Handle, i64, *mut Handle, i64, *mut Handle, i64) -> i64;

extern "C" {
    fn xs_custom_apply(
        fwd: Pass,
        bwd: Pass,
        err: extern "C" fn() -> *const c_char,
        inputs: *mut Handle,
        n_in: i64,
        outputs: *mut Handle,
        n_out: i64,
        error: *mut *mut c_char,
    ) -> i32;
    fn xs_conv_backward(
        grad_output: Handle,
        input: Handle,
        weight: Handle,
        stride: i64,
        padding: i64,
        output_padding: i64,
        transposed: i32,
        need_input: i32,
        grad_input: *mut Handle,
        grad_weight: *mut Handle,
        grad_bias: *mut Handle,
        error: *mut *mut c_char,
    ) -> i32;
    fn xs_instance_norm_backward(
        grad_output: Handle,
        y: Handle,
        rstd: Handle,
        grad_input: *mut Handle,
        error: *mut *mut c_char,
    ) -> i32;
    fn xs_leaky_relu_(x: Handle, slope: f64, error: *mut *mut c_char) -> i32;
    fn xs_wino4_available() -> i32;
    fn xs_wino4_grad_fits(co: i64) -> i32;
    fn xs_wino4_kernels(w: Handle, flip: i32, out: *mut Handle, error: *mut *mut c_char) -> i32;
    fn xs_wino4_conv(xp: Handle, u: Handle, bias: Handle, out: *mut Handle, error: *mut *mut c_char) -> i32;
    fn xs_wino4_conv_kernels(
        xp: Handle,
        w: Handle,
        flip: i32,
        bias: Handle,
        out: *mut Handle,
        error: *mut *mut c_char,
    ) -> i32;
    fn xs_wino4_kernel_grad(g: Handle, xp: Handle, out: *mut Handle, error: *mut *mut c_char) -> i32;
    fn xs_free_error(error: *mut c_char);
}

/// An autograd node: `forward` maps the inputs to `OUTPUTS` outputs and the intermediates its
/// backward pass needs; `backward` maps everything kept (the inputs, the outputs, the intermediates,
/// in that order) and the outputs' gradients to one gradient per input (None: no gradient).
pub trait Node {
    const OUTPUTS: usize;
    fn forward(inputs: &[Tensor]) -> (Vec<Tensor>, Vec<Tensor>);
    fn backward(kept: &[Tensor], grads: &[Tensor]) -> Vec<Option<Tensor>>;
}

/// The node `N` applied to `inputs`: its outputs, differentiable through `N::backward`.
pub fn apply<N: Node>(inputs: &[&Tensor]) -> Vec<Tensor> {
    let mut ins: Vec<Handle> = inputs.iter().map(|t| t.as_ptr() as Handle).collect();
    let mut outs: Vec<Handle> = vec![std::ptr::null_mut(); N::OUTPUTS];
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: the handles point to live tensors (borrowed for the call; the C++ side copies them);
    // the outputs are new tensors whose ownership passes to us.
    let rc = unsafe {
        xs_custom_apply(
            forward_pass::<N>,
            backward_pass::<N>,
            last_error,
            ins.as_mut_ptr(),
            ins.len() as i64,
            outs.as_mut_ptr(),
            outs.len() as i64,
            &mut error,
        )
    };
    check(rc, error, "autograd node");
    outs.into_iter().map(|p| unsafe { Tensor::from_ptr(p) }).collect()
}

/// A 2-D convolution's geometry (one group, dilation 1, the same on both axes): stride, padding,
/// output padding, and whether it is a transposed convolution (weights [Ci, Co, k, k]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeometry {
    pub stride: i64,
    pub padding: i64,
    pub output_padding: i64,
    pub transposed: bool,
}

impl ConvGeometry {
    /// A convolution (not transposed) of stride `stride` and zero padding `padding`.
    pub const fn conv(stride: i64, padding: i64) -> Self {
        ConvGeometry { stride, padding, output_padding: 0, transposed: false }
    }
}

/// The gradients of the convolution `geometry` of `input` with `weight` (and a bias), given the
/// output's gradient `grad_output`: the input's where `need_input` (None otherwise), the weight's and
/// the bias's (libtorch's `convolution_backward`).
pub fn conv_backward(
    grad_output: &Tensor,
    input: &Tensor,
    weight: &Tensor,
    geometry: ConvGeometry,
    need_input: bool,
) -> (Option<Tensor>, Tensor, Tensor) {
    let (mut gi, mut gw, mut gb): (Handle, Handle, Handle) =
        (std::ptr::null_mut(), std::ptr::null_mut(), std::ptr::null_mut());
    let mut error: *mut c_char = std::ptr::null_mut();
    let ConvGeometry { stride, padding, output_padding, transposed } = geometry;
    // SAFETY: as in `apply`; the results are new tensors whose ownership passes to us.
    let rc = unsafe {
        xs_conv_backward(
            grad_output.as_ptr() as Handle,
            input.as_ptr() as Handle,
            weight.as_ptr() as Handle,
            stride,
            padding,
            output_padding,
            transposed as i32,
            need_input as i32,
            &mut gi,
            &mut gw,
            &mut gb,
            &mut error,
        )
    };
    check(rc, error, "convolution backward");
    let gi = (!gi.is_null()).then(|| unsafe { Tensor::from_ptr(gi) });
    unsafe { (gi, Tensor::from_ptr(gw), Tensor::from_ptr(gb)) }
}

/// Instance normalisation's input gradient from its output `y` ([N, C, H, W]) and inverse deviation
/// `rstd` ([N, C]), given the output's gradient `g`: rstd (g - mean(g) - y mean(g y)), the means over
/// each image's channel, in one pass of libtorch's fused group-norm backward kernel (the written-out
/// formula takes six).
pub fn instance_norm_backward(g: &Tensor, y: &Tensor, rstd: &Tensor) -> Tensor {
    let mut gi: Handle = std::ptr::null_mut();
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: as in `apply`; the result is a new tensor whose ownership passes to us.
    let rc = unsafe {
        xs_instance_norm_backward(
            g.as_ptr() as Handle,
            y.as_ptr() as Handle,
            rstd.as_ptr() as Handle,
            &mut gi,
            &mut error,
        )
    };
    check(rc, error, "instance norm backward");
    unsafe { Tensor::from_ptr(gi) }
}

/// The leaky ReLU of slope `slope` in place (libtorch's `leaky_relu_`; tch's has the slope 0.01),
/// recorded by autograd, whose node keeps the result: for a tensor nothing else keeps for a backward
/// pass or reads afterwards, such as a layer's fresh output.
pub fn leaky_relu_(x: &mut Tensor, slope: f64) {
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: a live tensor, modified in place by libtorch.
    let rc = unsafe { xs_leaky_relu_(x.as_mut_ptr() as Handle, slope, &mut error) };
    check(rc, error, "leaky ReLU");
}

/// Whether this CPU runs `src/winograd4x4.cpp`'s F(4x4) kernels (AVX-512 F), asked once.
pub fn wino4_available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    // SAFETY: a query of the CPU's features, no arguments.
    *AVAILABLE.get_or_init(|| unsafe { xs_wino4_available() } != 0)
}

/// F(4x4)'s transformed kernels U = G g G^T of `w` [Co, Ci, 3, 3] as [36, Co, Ci] (`winograd::kernels_4x4`'s
/// values), or with `flip` of the kernels turned by 180 degrees and transposed ([36, Ci, Co], for the
/// input's gradient), in `src/winograd4x4.cpp`'s kernels. No graph.
pub fn wino4_kernels(w: &Tensor, flip: bool) -> Tensor {
    let mut out: Handle = std::ptr::null_mut();
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: as in `apply`; the result is a new tensor whose ownership passes to us.
    let rc = unsafe { xs_wino4_kernels(w.as_ptr() as Handle, flip as i32, &mut out, &mut error) };
    check(rc, error, "F(4x4) kernel transform");
    unsafe { Tensor::from_ptr(out) }
}

/// The 3x3 convolution of the padded float input `xp` [N, Ci, H + 2, W + 2] (H, W multiples of 4) by
/// F(4x4) with the transformed kernels `u` (`winograd::kernels_4x4`) and bias `b`, in
/// `src/winograd4x4.cpp`'s kernels (where `wino4_available`). No graph.
pub fn wino4_conv(xp: &Tensor, u: &Tensor, b: Option<&Tensor>) -> Tensor {
    let mut out: Handle = std::ptr::null_mut();
    let mut error: *mut c_char = std::ptr::null_mut();
    let bias = b.map_or(std::ptr::null_mut(), |b| b.as_ptr() as Handle);
    // SAFETY: as in `apply`; the result is a new tensor whose ownership passes to us.
    let rc = unsafe { xs_wino4_conv(xp.as_ptr() as Handle, u.as_ptr() as Handle, bias, &mut out, &mut error) };
    check(rc, error, "F(4x4) convolution");
    unsafe { Tensor::from_ptr(out) }
}

/// `wino4_conv` with the kernels `w` [Co, Ci, 3, 3] themselves (with `flip`, turned by 180 degrees and
/// transposed, as `wino4_kernels`), transformed in the kernels' own scratch memory: for passes that
/// use them once (training's). No graph.
pub fn wino4_conv_kernels(xp: &Tensor, w: &Tensor, flip: bool, b: Option<&Tensor>) -> Tensor {
    let mut out: Handle = std::ptr::null_mut();
    let mut error: *mut c_char = std::ptr::null_mut();
    let bias = b.map_or(std::ptr::null_mut(), |b| b.as_ptr() as Handle);
    // SAFETY: as in `apply`; the result is a new tensor whose ownership passes to us.
    let rc = unsafe {
        xs_wino4_conv_kernels(xp.as_ptr() as Handle, w.as_ptr() as Handle, flip as i32, bias, &mut out, &mut error)
    };
    check(rc, error, "F(4x4) convolution");
    unsafe { Tensor::from_ptr(out) }
}

/// Whether `wino4_kernel_grad` takes an output gradient with `co` channels (the C++ side's rule: a
/// multiple of its products' 32 columns).
pub fn wino4_grad_fits(co: i64) -> bool {
    // SAFETY: arithmetic on one integer.
    unsafe { xs_wino4_grad_fits(co) != 0 }
}

/// The kernels' gradient ([Co, Ci, 3, 3]) of the 3x3 convolution of `xp` [N, Ci, H + 2, W + 2] whose
/// output has the gradient `g` [N, Co, H, W] (Co a multiple of 32), by F(4x4) in
/// `src/winograd4x4.cpp`'s kernels. No graph.
pub fn wino4_kernel_grad(g: &Tensor, xp: &Tensor) -> Tensor {
    let mut out: Handle = std::ptr::null_mut();
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: as in `apply`; the result is a new tensor whose ownership passes to us.
    let rc = unsafe { xs_wino4_kernel_grad(g.as_ptr() as Handle, xp.as_ptr() as Handle, &mut out, &mut error) };
    check(rc, error, "F(4x4) kernel gradient");
    unsafe { Tensor::from_ptr(out) }
}

/// Panics with "`what` failed: " and the C++ side's message where a call returned non-zero.
fn check(rc: i32, error: *mut c_char, what: &str) {
    if rc != 0 {
        panic!("{what} failed: {}", take_error(error));
    }
}

fn take_error(error: *mut c_char) -> String {
    if error.is_null() {
        return "unknown error".into();
    }
    // SAFETY: a NUL-terminated message the C++ side allocated for us.
    let m = unsafe { CStr::from_ptr(error) }.to_string_lossy().into_owned();
    unsafe { xs_free_error(error) };
    m
}

thread_local! {
    /// The message of the last failed pass on this thread (read by the C++ side right after).
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

extern "C" fn last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// Owned tensors from the C++ side's handles (each a new reference for us).
unsafe fn owned(p: *mut Handle, n: i64) -> Vec<Tensor> {
    (0..n as usize).map(|i| Tensor::from_ptr(*p.add(i))).collect()
}

/// Hands a tensor's reference over to the C++ side.
fn release(t: Tensor) -> Handle {
    let t = std::mem::ManuallyDrop::new(t);
    t.as_ptr() as Handle
}

/// Runs `f`, turning a panic into a message for `last_error` and -1.
fn guarded(f: impl FnOnce() -> i64) -> i64 {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(n) => n,
        Err(e) => {
            let m = e
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "panic".into());
            LAST_ERROR.with(|l| *l.borrow_mut() = CString::new(m.replace('\0', " ")).unwrap_or_default());
            -1
        }
    }
}

extern "C" fn forward_pass<N: Node>(
    inputs: *mut Handle,
    n_in: i64,
    outputs: *mut Handle,
    n_out: i64,
    saved: *mut Handle,
    max_saved: i64,
) -> i64 {
    guarded(|| {
        // SAFETY: n_in new references from the C++ side; room for n_out and max_saved handles.
        let ins = unsafe { owned(inputs, n_in) };
        let (outs, keep) = N::forward(&ins);
        assert!(outs.len() == n_out as usize, "a node returned {} outputs, not {n_out}", outs.len());
        assert!(keep.len() <= max_saved as usize, "a node kept {} tensors, over {max_saved}", keep.len());
        let n_keep = keep.len() as i64;
        for (i, t) in outs.into_iter().enumerate() {
            unsafe { *outputs.add(i) = release(t) };
        }
        for (i, t) in keep.into_iter().enumerate() {
            unsafe { *saved.add(i) = release(t) };
        }
        n_keep
    })
}

extern "C" fn backward_pass<N: Node>(
    kept: *mut Handle,
    n_kept: i64,
    grads: *mut Handle,
    n_grads: i64,
    grad_inputs: *mut Handle,
    n_in: i64,
) -> i64 {
    guarded(|| {
        // SAFETY: as in `forward_pass`.
        let (kept, grads) = unsafe { (owned(kept, n_kept), owned(grads, n_grads)) };
        let gi = N::backward(&kept, &grads);
        assert!(gi.len() == n_in as usize, "a node returned {} gradients for {n_in} inputs", gi.len());
        for (i, g) in gi.into_iter().enumerate() {
            unsafe { *grad_inputs.add(i) = g.map_or(std::ptr::null_mut(), release) };
        }
        0
    })
}
