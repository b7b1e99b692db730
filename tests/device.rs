//! libtorch is installed and works on the chosen device ($XSTEREO_TEST_DEVICE, default auto): a broken
//! install fails here.

use tch::{Kind, Tensor};

#[test]
fn a_tensor_computes_on_the_chosen_device() {
    let name = std::env::var("XSTEREO_TEST_DEVICE").unwrap_or_else(|_| "auto".into());
    let dev = xstereo::device::parse_device(&name).unwrap();
    let a = Tensor::arange(6, (Kind::Float, dev)).view([2, 3]);
    let b = a.matmul(&a.transpose(0, 1));
    assert_eq!(b.device(), dev);
    // [[0,1,2],[3,4,5]] x its transpose = [[5,14],[14,50]]
    let v: Vec<f32> = Vec::try_from(b.to_device(tch::Device::Cpu).view([-1])).unwrap();
    assert_eq!(v, vec![5.0, 14.0, 14.0, 50.0]);
}

#[test]
fn device_names_parse_and_bad_ones_are_explained() {
    assert_eq!(xstereo::device::parse_device("cpu").unwrap(), tch::Device::Cpu);
    let e = format!("{:#}", xstereo::device::parse_device("tpu").unwrap_err());
    assert!(e.contains("auto, cpu, cuda"), "{e}");
    if !tch::Cuda::is_available() {
        let e = format!("{:#}", xstereo::device::parse_device("cuda:0").unwrap_err());
        assert!(e.contains("CUDA device"), "{e}");
    }
}

/// The default allocator policy (`XSTEREO_MALLOC` unset: `trim`) hands a step's freed memory back at
/// the next step boundary: 1.2 GB taken from the heap and freed stays resident until `trim_heap`, and
/// is gone after it. (Under `heap` it would stay: the 256x192 peak's 150-200 MB of it.)
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[test]
fn the_default_allocator_policy_hands_freed_memory_back_at_step_boundaries() {
    use xstereo::device::{malloc_policy, rss_mb, trim_heap, tune_cpu_allocator, MallocPolicy};
    if std::env::var_os("XSTEREO_MALLOC").is_some() {
        eprintln!("skipped: XSTEREO_MALLOC is set, so the default policy is not in force");
        return;
    }
    assert_eq!(malloc_policy(), MallocPolicy::Trim);
    tune_cpu_allocator();
    // 48 blocks of 25 MB, each written so it is resident; from the heap (tune_cpu_allocator turns
    // glibc's mmap of large blocks off), then freed.
    let blocks: Vec<Vec<u8>> = (0..48).map(|i| vec![i as u8 + 1; 25 << 20]).collect();
    let held = rss_mb();
    assert!(blocks.iter().all(|b| b[12345] != 0));
    drop(blocks);
    let freed = rss_mb();
    trim_heap();
    let trimmed = rss_mb();
    assert!(held - freed < 300.0, "the heap kept its free memory: {held:.0} MB held, {freed:.0} MB after free");
    assert!(freed - trimmed > 900.0, "trim_heap handed back too little: {freed:.0} -> {trimmed:.0} MB");
}
