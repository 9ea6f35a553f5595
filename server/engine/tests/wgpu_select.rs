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
