//! Native-API messages built from plain arrays, and the preset names: one place for the
//! clients, the recorder, the benchmarks and the tests. (The server turns its engine's scenes
//! into requests with these; this crate knows no engine types.)
use crate::planner as pb;

/// Little-endian f32 bytes, the wire form of image features.
pub fn f32_le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A scene with its `[tokens, channels]` image features sent as f32.
pub fn scene(
    ego_status: Vec<f32>,
    history: Vec<f32>,
    tokens: usize,
    channels: usize,
    image: &[f32],
) -> pb::Scene {
    pb::Scene {
        ego_status,
        history,
        image_features: Some(pb::ImageFeatures {
            tokens: tokens as u32,
            channels: channels as u32,
            dtype: pb::Dtype::F32 as i32,
            data: f32_le_bytes(image).into(),
        }),
    }
}

pub fn weights(w: [f32; 5]) -> pb::Preference {
    pb::Preference {
        kind: Some(pb::preference::Kind::Weights(pb::Weights {
            nc: w[0],
            dac: w[1],
            ep: w[2],
            ttc: w[3],
            c: w[4],
        })),
    }
}

/// The native API's presets and the names a model's manifest gives their weights.
pub const PRESETS: [(pb::Preset, &str); 4] = [
    (pb::Preset::Conservative, "conservative"),
    (pb::Preset::Balanced, "balanced"),
    (pb::Preset::Aggressive, "aggressive"),
    (pb::Preset::Comfort, "comfort"),
];

/// The manifest's name of a preset; `None` for `PRESET_UNSPECIFIED`.
pub fn preset_name(p: pb::Preset) -> Option<&'static str> {
    PRESETS.iter().find(|(q, _)| *q == p).map(|(_, n)| *n)
}

/// The preset a manifest name stands for (exact, lower case).
pub fn preset_named(name: &str) -> Option<pb::Preset> {
    PRESETS.iter().find(|(_, n)| *n == name).map(|(p, _)| *p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_named_preset_has_a_name_and_back() {
        for p in [
            pb::Preset::Conservative,
            pb::Preset::Balanced,
            pb::Preset::Aggressive,
            pb::Preset::Comfort,
        ] {
            let name = preset_name(p).unwrap();
            assert_eq!(preset_named(name), Some(p));
        }
        assert_eq!(preset_name(pb::Preset::Unspecified), None);
        assert_eq!(preset_named("Balanced"), None);
    }
}
