// Link-time settings for libtorch: an rpath to libtorch's lib/ so the binary runs without
// LD_LIBRARY_PATH, and --no-as-needed so libtorch_cuda stays linked and CUDA is seen where a driver
// exists (tch-rs issues #907, #177). torch-sys tells us where libtorch is through DEP_TCH_LIBTORCH_LIB.
// And `src/autograd.cpp` (what tch does not expose: autograd nodes with Rust passes, a convolution's
// weight gradient alone) and `src/winograd4x4.cpp` (F(4x4) convolution kernels for AVX-512 CPUs),
// compiled against libtorch's headers as torch-sys compiles its own wrapper.
fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    println!("cargo:rerun-if-changed=src/autograd.cpp");
    println!("cargo:rerun-if-changed=src/winograd4x4.cpp");
    let lib = std::env::var("DEP_TCH_LIBTORCH_LIB")
        .ok()
        .or_else(|| std::env::var("LIBTORCH").ok().map(|p| format!("{p}/lib")));
    let Some(lib) = lib else { panic!("build.rs: libtorch not found (set LIBTORCH: scripts/libtorch.sh --env)") };
    let include = std::path::Path::new(&lib).join("../include");
    // The OpenMP runtime libtorch ships (PyPI's lib/libgomp.so.1; libtorch's zip names it
    // libgomp-<hash>.so.1): ATen's `parallel_for` is OpenMP pragmas in its headers, so the F(4x4)
    // kernels are compiled with -fopenmp and linked to that same runtime (one thread pool). Where none
    // is found they are compiled without and run on one thread.
    let gomp = std::fs::read_dir(&lib).ok().and_then(|d| {
        d.filter_map(|e| e.ok().map(|e| e.path())).find(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("libgomp") && n.ends_with(".so.1"))
        })
    });
    let mut build = cc::Build::new();
    if gomp.is_some() {
        build.flag("-fopenmp");
    }
    build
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
        .file("src/winograd4x4.cpp")
        .compile("xstereo_autograd");
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    if let Some(gomp) = &gomp {
        println!("cargo:rustc-link-arg={}", gomp.display());
    }
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        if std::path::Path::new(&lib).join("libtorch_cuda.so").exists() {
            println!("cargo:rustc-link-arg=-ltorch_cuda");
        }
        println!("cargo:rustc-link-arg=-ltorch");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
