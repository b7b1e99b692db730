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
