//! Device selection (`--device auto|cpu|cuda[:N]`) and the thread count, both set once per process.

use anyhow::{bail, Result};
use tch::Device;

/// Settings for speed on `device`: on CUDA, cuDNN autotuning (the networks always see one input size,
/// so the search runs once per shape). TF32 for cuDNN convolutions is libtorch's default already, and
/// the networks have no matrix products outside convolutions.
pub fn tune_for(device: Device) {
    if matches!(device, Device::Cuda(_)) {
        tch::Cuda::cudnn_set_benchmark(true);
    }
}

/// The libtorch this build is pinned to (`scripts/libtorch.sh` installs it; checkpoints record it).
pub const LIBTORCH_VERSION: &str = "2.11.0";

/// Peak resident memory of this process in MB since it started or since the last `reset_peak_rss`
/// (Linux's VmHWM); NaN where /proc is not there.
pub fn peak_rss_mb() -> f64 {
    proc_status_mb("VmHWM:")
}

/// Resident memory of this process now in MB (Linux's VmRSS); NaN where /proc is not there.
pub fn rss_mb() -> f64 {
    proc_status_mb("VmRSS:")
}

/// A field of /proc/self/status given in kB, in MB.
fn proc_status_mb(field: &str) -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with(field)).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

/// Restarts the peak `peak_rss_mb` reports at the current resident memory (Linux: "5" written to
/// /proc/self/clear_refs); false where that cannot be done.
pub fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Parses a device name; `auto` is CUDA:0 where libtorch sees a GPU, else the CPU.
pub fn parse_device(name: &str) -> Result<Device> {
    let name = name.trim().to_ascii_lowercase();
    let dev = match name.as_str() {
        "auto" => Device::cuda_if_available(),
        "cpu" => Device::Cpu,
        "cuda" | "gpu" => Device::Cuda(0),
        s if s.starts_with("cuda:") => match s[5..].parse::<usize>() {
            Ok(i) => Device::Cuda(i),
            Err(_) => bail!("--device {name}: expected cuda:N with N a GPU index"),
        },
        _ => bail!("--device {name}: expected auto, cpu, cuda or cuda:N"),
    };
    if let Device::Cuda(i) = dev {
        let n = tch::Cuda::device_count() as usize;
        if i >= n {
            bail!("--device {name}: libtorch sees {n} CUDA device(s) on this machine");
        }
        tch::Cuda::cudnn_set_benchmark(true);
    }
    Ok(dev)
}

pub fn device_name(d: Device) -> String {
    match d {
        Device::Cpu => "cpu".into(),
        Device::Cuda(i) => format!("cuda:{i}"),
        other => format!("{other:?}").to_lowercase(),
    }
}

/// Sets libtorch's intra-op threads once (0 leaves libtorch's default). Returns the count in force.
pub fn set_threads(threads: usize) -> usize {
    if threads > 0 {
        tch::set_num_threads(threads as i32);
        tch::set_num_interop_threads(1.max(threads as i32 / 2));
    }
    tch::get_num_threads() as usize
}

/// How the CPU allocator is set (glibc only), from `XSTEREO_MALLOC`, read once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MallocPolicy {
    /// Freed large buffers stay in the process heap for reuse, never handed back.
    Heap,
    /// `Heap`, and the free memory handed back to the system at step boundaries of training where
    /// much is free in a large heap (`trim_heap`): the default since 2026-12-25. At 256x192 (paper
    /// widths, batch 1) the peak read 1911 MB against 2178-2195 under `Heap`, within the host's
    /// spread in time (page faults where the next step reuses the memory); at cpu-small's 128x128 it
    /// does not fire.
    Trim,
    /// glibc's own defaults.
    System,
}

/// The allocator policy in force: `XSTEREO_MALLOC=heap|trim|system` (unset: `trim`; any other value
/// is named in a warning and the default taken).
pub fn malloc_policy() -> MallocPolicy {
    static POLICY: std::sync::OnceLock<MallocPolicy> = std::sync::OnceLock::new();
    *POLICY.get_or_init(|| match std::env::var("XSTEREO_MALLOC").as_deref() {
        Err(_) | Ok("trim") => MallocPolicy::Trim,
        Ok("heap") => MallocPolicy::Heap,
        Ok("system") => MallocPolicy::System,
        Ok(other) => {
            // Read before logging is set up (the allocator is set before anything else).
            eprintln!("warning: XSTEREO_MALLOC={other}: expected heap, trim or system; using trim");
            MallocPolicy::Trim
        }
    })
}

/// Keeps large freed buffers in the process heap for reuse (glibc only; under
/// `XSTEREO_MALLOC=system` glibc's defaults stay). libtorch's CPU allocator takes every tensor from
/// `malloc`; glibc serves blocks over 32 MB with fresh `mmap`s and unmaps them on free, so each large
/// activation of a step is page-faulted and zeroed by the kernel again. Measured on the paper preset
/// at 512x384 (2 cores): page faults 6.2 M -> 2.0 M and system time 17 -> 9 s over two iterations and
/// the inference runs, the iteration 3 % and the inference 7 % faster, peak memory no higher. Call it
/// first, before any tensor.
pub fn tune_cpu_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        if malloc_policy() == MallocPolicy::System {
            return;
        }
        extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_TOP_PAD: i32 = -2;
        const M_MMAP_MAX: i32 = -4;
        // SAFETY: mallopt only changes glibc's allocation policy; called before other threads exist.
        unsafe {
            mallopt(M_MMAP_MAX, 0);
            mallopt(M_TRIM_THRESHOLD, i32::MAX);
            mallopt(M_TOP_PAD, 256 << 20);
        }
    }
}

/// At a step boundary of training, under `MallocPolicy::Trim` (the default): hands the heap's free
/// memory back to the system (glibc's `malloc_trim(0)`, which releases every free page, not only the
/// heap's top) where glibc counts over 512 MB free in a heap of at least 1 GB (its counts include
/// the 256 MB the heap is grown by ahead of use, not yet resident). What a step frees stays resident
/// under `heap` and is counted again in the next step's peak wherever that step cannot reuse it in
/// place (a buffer of another size, or one freed between live ones); trimmed, it costs a page fault
/// when reused. Smaller heaps are left as they are: the cpu-small preset's steps leave 510-530 MB free
/// of a 651 MB heap, where trimming cost 4-65 % of an iteration in faults and saved 28-43 MB. The
/// paper preset's at 256x192 leave 350-1070 MB of 1.3-2.0 GB, and at 750-765 MB (under the bound of
/// 768 MB the policy had first) the next step grew the heap to a peak of 2055 MB instead of 1911.
pub fn trim_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        if malloc_policy() != MallocPolicy::Trim {
            return;
        }
        /// glibc's `struct mallinfo2` (all fields `size_t`).
        #[repr(C)]
        struct MallInfo2 {
            arena: usize,
            ordblks: usize,
            smblks: usize,
            hblks: usize,
            hblkhd: usize,
            usmblks: usize,
            fsmblks: usize,
            uordblks: usize,
            fordblks: usize,
            keepcost: usize,
        }
        extern "C" {
            fn mallinfo2() -> MallInfo2;
            fn malloc_trim(pad: usize) -> i32;
        }
        const TRIM_ABOVE: usize = 512 << 20;
        const TRIM_ARENA: usize = 1 << 30;
        // SAFETY: mallinfo2 only reads the allocator's statistics; malloc_trim only hands free memory
        // back to the system.
        unsafe {
            let m = mallinfo2();
            if m.fordblks > TRIM_ABOVE && m.arena >= TRIM_ARENA {
                malloc_trim(0);
            }
        }
    }
}
