// Link-time settings for libtorch: an rpath to libtorch's lib/ so the binary runs without
// LD_LIBRARY_PATH, and --no-as-needed so libtorch_cuda stays linked and CUDA is seen where a driver
// exists (tch-rs issues #907, #177). torch-sys tells us where libtorch is through DEP_TCH_LIBTORCH_LIB.
// And `src/autograd.cpp` (what tch does not expose: autograd nodes with Rust passes, a convolution's
// weight gradient alone), compiled against libtorch's headers as torch-sys compiles its own wrapper.
fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    println!("cargo:rerun-if-changed=src/autograd.cpp");
    let lib = std::env::var("DEP_TCH_LIBTORCH_LIB")
        .ok()
        .or_else(|| std::env::var("LIBTORCH").ok().map(|p| format!("{p}/lib")));
    let Some(lib) = lib else { panic!("build.rs: libtorch not found (set LIBTORCH: scripts/libtorch.sh --env)") };
    let include = std::path::Path::new(&lib).join("../include");
    cc::Build::new()
        .cpp(true)
        .pic(true)
        .warnings(false)
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        .flag("-std=c++17")
        .flag(format!(
            "-D_GLIBCXX_USE_CXX11_ABI={}",
            std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".to_owned())
        ))
        .flag("-DGLOG_USE_GLOG_EXPORT")
        .file("src/autograd.cpp")
        .compile("xstereo_autograd");
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        if std::path::Path::new(&lib).join("libtorch_cuda.so").exists() {
            println!("cargo:rustc-link-arg=-ltorch_cuda");
        }
        println!("cargo:rustc-link-arg=-ltorch");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
