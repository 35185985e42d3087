//! Opening the wgpu device, optionally without Vulkan's robust buffer
//! access.
//!
//! wgpu enables `robustBufferAccess` (and `robustBufferAccess2` where the
//! device has it) on every Vulkan device it opens, so that no shader can
//! read or write past a binding; the driver then bounds every storage
//! access in the compiled shader. This crate's shaders keep their own
//! accesses in range (the host checks every op's shapes), so the driver's
//! bounds are redundant there; [`request_device`] can open the device with
//! both features off (`GpuOptions::robust_access`): the same device wgpu
//! would open (its extensions and features, queue family 0), made with
//! `vkCreateDevice` here and handed to wgpu through its hal.
use crate::{Result, WgpuError};
use ash::vk;

/// The device and queue for `desc` on `adapter`; with `robust_access`
/// false and a Vulkan adapter, without robust buffer access (elsewhere as
/// wgpu opens it, which the caller learns from the returned flag: whether
/// robust buffer access is on).
pub(crate) fn request_device(
    adapter: &wgpu::Adapter,
    desc: &wgpu::DeviceDescriptor<'_>,
    robust_access: bool,
) -> Result<(wgpu::Device, wgpu::Queue, bool)> {
    let name = adapter.get_info().name;
    if !robust_access && adapter.get_info().backend == wgpu::Backend::Vulkan {
        let (device, queue) = open_vulkan_without_robust_access(adapter, desc)
            .map_err(|e| WgpuError::Device(format!("{name} without robust access: {e}")))?;
        return Ok((device, queue, false));
    }
    let (device, queue) = pollster::block_on(adapter.request_device(desc))
        .map_err(|e| WgpuError::Device(format!("{name}: {e}")))?;
    Ok((device, queue, true))
}

fn open_vulkan_without_robust_access(
    adapter: &wgpu::Adapter,
    desc: &wgpu::DeviceDescriptor<'_>,
) -> std::result::Result<(wgpu::Device, wgpu::Queue), String> {
    use wgpu::hal::api::Vulkan;
    // SAFETY: the hal adapter is only used here, while `adapter` lives, to
    // make a device from it and hand that device back to `adapter`.
    let hal = unsafe { adapter.as_hal::<Vulkan>() }.ok_or("not a Vulkan adapter")?;
    let features = desc.required_features;
    let extensions = hal.required_device_extensions(features);
    let mut phd_features = hal.physical_device_features(&extensions, features);
    let mut core = phd_features.get_core();
    core.robust_buffer_access = vk::FALSE;
    let extension_names: Vec<*const std::ffi::c_char> =
        extensions.iter().map(|e| e.as_ptr()).collect();
    let priorities = [1.0f32];
    // Queue family 0, as wgpu-hal's own `open` takes.
    let queues = [vk::DeviceQueueCreateInfo::default()
        .queue_family_index(0)
        .queue_priorities(&priorities)];
    let info = vk::DeviceCreateInfo::default()
        .queue_create_infos(&queues)
        .enabled_extension_names(&extension_names);
    let mut info = phd_features.add_to_device_create(info);
    info.p_enabled_features = &core;
    // robustBufferAccess2 lives in the robustness2 struct of the chain.
    let mut next = info.p_next as *mut vk::BaseOutStructure<'_>;
    while !next.is_null() {
        // SAFETY: every struct of the chain starts with sType and pNext
        // (BaseOutStructure), and each was pushed from a `&mut` that
        // `phd_features` holds for as long as `info` is used.
        unsafe {
            if (*next).s_type == vk::StructureType::PHYSICAL_DEVICE_ROBUSTNESS_2_FEATURES_EXT {
                (*next.cast::<vk::PhysicalDeviceRobustness2FeaturesEXT<'_>>())
                    .robust_buffer_access2 = vk::FALSE;
            }
            next = (*next).p_next;
        }
    }
    // SAFETY: the create info is wgpu-hal's own for these features, less
    // the two robust buffer accesses; the device is handed to wgpu-hal with
    // the same extensions, features and queue family, as `device_from_raw`
    // asks.
    let raw = unsafe {
        hal.shared_instance()
            .raw_instance()
            .create_device(hal.raw_physical_device(), &info, None)
    }
    .map_err(|e| format!("vkCreateDevice: {e}"))?;
    let open = unsafe {
        hal.device_from_raw(
            raw,
            None,
            &extensions,
            features,
            &desc.required_limits,
            &desc.memory_hints,
            0,
            0,
        )
    }
    .map_err(|e| format!("wgpu-hal: {e}"))?;
    drop(hal);
    // SAFETY: `open` was made from this adapter with the descriptor's
    // features and limits.
    unsafe { adapter.create_device_from_hal(open, desc) }.map_err(|e| e.to_string())
}
