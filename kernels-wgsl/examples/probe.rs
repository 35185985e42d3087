//! Lists the adapters wgpu finds (honouring WGPU_BACKEND), with features and limits:
//! `cargo run -p fastslow-kernels-wgsl --example probe`.
fn main() {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    for a in adapters {
        let i = a.get_info();
        println!("{:?}", i);
        println!("features {:?}", a.features());
        println!("limits {:?}", a.limits());
    }
}
