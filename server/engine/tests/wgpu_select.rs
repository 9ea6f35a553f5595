//! Backend selection: `Wgpu` forces wgpu on any Vulkan adapter (lavapipe included) and names
//! it; `Auto` takes wgpu only on a hardware adapter, else the CPU backend.
#![cfg(feature = "wgpu")]

mod common;

use evadrive_engine::backend::wgpu::context::{probe, AdapterPolicy};
use evadrive_engine::{BackendKind, Engine};

#[test]
fn wgpu_forced_and_auto_choice() {
    let Some(forced) = common::wgpu_engine("tiny") else {
        return;
    };
    assert_eq!(forced.backend_name(), "wgpu");
    assert!(!forced.adapter().is_empty() && forced.adapter() != "cpu");
    let auto = Engine::load(common::model_dir("tiny"), BackendKind::Auto).unwrap();
    match probe(AdapterPolicy::Hardware) {
        Some(info) => {
            assert_eq!(
                auto.backend_name(),
                "wgpu",
                "hardware adapter {}",
                info.name
            );
            assert!(auto.adapter().contains(&info.name));
        }
        None => assert_eq!(
            (auto.backend_name(), auto.adapter().as_str()),
            ("cpu-faer", "cpu")
        ),
    }
}

/// The wgpu backend cannot run the gather critic yet (format 4, models/README.md §5b): it
/// refuses the model at load, naming the file and why, and `Auto` takes the CPU.
#[test]
fn wgpu_refuses_the_gather_critic() {
    let dir = common::model_dir("gathered");
    let e = Engine::load(&dir, BackendKind::WgpuSoftware)
        .err()
        .expect("wgpu refuses a gather model");
    let msg = e.to_string();
    assert!(
        msg.contains("manifest.json") && msg.contains("gather critic"),
        "{msg}"
    );
    let auto = Engine::load(&dir, BackendKind::Auto).unwrap();
    assert_eq!(auto.backend_name(), "cpu-faer");
}
